"""Lockstep HIL: the unchanged firmware flies the simulated robot in one process, on a simulated clock.

Wiring (docs/design.md §12): python-can ``virtual`` buses (channel names unique per run), one
:class:`~hil.robot.odrive_sim.SimOdrive` per bus, :class:`~hil.robot.imu_sim.ImuSimulator` over a
:class:`~drivers.mavlink_link.MemoryLink`, and the firmware (:class:`firmware_py.firmware.Firmware`
with :class:`~drivers.odrive.OdriveDriver` and :class:`~drivers.mavlink_imu.MavlinkImu`, as
``agro run`` builds them) on a :class:`~firmware_py.clock.SimClock`. The firmware's
``run`` loop calls ``clock.sleep_until(t_{k+1})`` after step k; the clock's ``on_advance(t_k,
t_{k+1})`` is where the world moves:

    SimOdrives consume the step's setpoints → robot integrates [t_k, t_{k+1}) (ZOH) →
    encoder feedback at t_{k+1} → IMU samples the truth at t_{k+1} → CAN sniffers log frames

so step k+1 reads x(t_{k+1}) with zero latency, exactly the sampling of ``agro sim``.
Nothing depends on wall time: the same seed gives byte-identical CAN traffic
(:attr:`LockstepResult.frame_log`).

Metrics: t = 0 is the first AIRBORNE cycle (control start), as in ``agro sim``; the window
ends at ground impact. settle_ms etc. are computed from the robot's *true* attitude.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import can
import numpy as np

from drivers import cansimple as cs
from drivers.can_driver import CanAxesDriver
from drivers.flightlog import FlightRecorder
from drivers.mavlink_imu import MavlinkImu
from drivers.mavlink_link import MemoryLink
from drivers.protocols import TorqueFrames, is_zero_torque
from firmware_py.assembly import build_firmware
from firmware_py.clock import SimClock
from firmware_py.config import Config
from firmware_py.config_overlay import difference
from firmware_py.control import make_law
from firmware_py.firmware import Firmware
from firmware_py.rerun import SCENARIO_OVERRIDES_KEY
from firmware_py.state_machine import State
from firmware_py.telemetry import Recorder
from hil.metrics import settle_ms, smoothness
from hil.runners.lockstep_bus import LockstepChannel
from hil.runners.rig import FaultyBus, ImuRig, MotorRig, SimPort, fault_window_ns, first_fault_ns
from hil.scenario import Scenario

_RUN_IDS = itertools.count()
TRAJECTORY_STEP_MS = 10.0           # HilResult.trajectory_deg: served summaries carry it


def unique_channel(prefix: str) -> str:
    """A virtual-bus channel name no other run in this process (or another) shares."""
    return f"{prefix}-{os.getpid()}-{next(_RUN_IDS)}-{time.monotonic_ns()}"


def unique_channels(cfg: Config, prefix: str) -> dict[str, str]:
    """Bus name → a private virtual channel (:func:`unique_channel`) for every bus of ``cfg``."""
    tag = unique_channel(prefix)
    return {b.name: f"{tag}-{b.name}" for b in cfg.can.buses}


def virtual_bus(channel: str) -> can.BusABC:
    """One python-can ``virtual`` node on ``channel`` (it does not receive its own frames)."""
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


@dataclass
class FlightSeries:
    """Per control period k (t_k on the run clock): truth, firmware state and commands."""

    t_ns: list[int] = field(default_factory=list)
    attitude_rad: list[tuple[float, float, float]] = field(default_factory=list)
    rates_rad_s: list[tuple[float, float, float]] = field(default_factory=list)
    state: list[int] = field(default_factory=list)
    body_cmd_nm: list[tuple[float, float, float]] = field(default_factory=list)
    applied_nm: list[tuple[float, ...]] = field(default_factory=list)
    wheel_speed_rad_s: list[tuple[float, ...]] = field(default_factory=list)
    delta_rad: list[tuple[float, ...]] = field(default_factory=list)
    l_hat: list[tuple[float, float, float]] = field(default_factory=list)
    fw_delta_rad: list[tuple[float, float]] = field(default_factory=list)   # δ1, δ2 the firmware uses


@dataclass
class HilResult:
    """One HIL run: series, counters and the evaluation against the scenario's expectation."""

    scenario: Scenario
    controller: str
    mode: str
    adaptive: bool
    period_s: float
    series: FlightSeries
    frame_log: list[tuple[int, str, int, bytes]]
    frames_sent: int
    frames_received: int
    frames_lost: int
    overruns: int
    wall_s: float
    sim_s: float
    fault_reason: str
    extra: dict[str, Any] = field(default_factory=dict)
    torque_frames: TorqueFrames | None = None    # which logged frames are torque commands, per protocol
    torque_limit_nm: float = 0.0    # per-axis body-torque limit: the ±25 % band of ``torque_reversals``
    cpu_s: float = 0.0              # process CPU time of the whole run (set-up included); 0 = not measured

    # ------------------------------------------------------------ evaluation ---
    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf

    @property
    def realtime_factor_cpu(self) -> float | None:
        """Simulated seconds per CPU second of this process (what one core delivers, whatever the
        machine's load does to the wall clock); None when not measured."""
        return self.sim_s / self.cpu_s if self.cpu_s > 0 else None

    def _first(self, state: State) -> int | None:
        for k, s in enumerate(self.series.state):
            if s == state:
                return k
        return None

    @property
    def impact_ns(self) -> int:
        return round(self.scenario.throw.impact_time_s * 1e9)

    def flight_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, int | None]:
        """(t_s since control start, truth attitude (rad), body torque cmd, control start index)
        for the control periods in [control start, impact)."""
        k0 = self._first(State.AIRBORNE)
        ser = self.series
        t = np.asarray(ser.t_ns, dtype=np.int64)
        if k0 is None:
            return np.empty(0), np.empty((0, 3)), np.empty((0, 3)), None
        k1 = int(np.searchsorted(t, self.impact_ns, side="left"))
        k1 = min(max(k1, k0 + 1), len(t))
        att = np.asarray(ser.attitude_rad[k0:k1])
        body = np.asarray(ser.body_cmd_nm[k0:k1])
        ts = (t[k0:k1] - t[k0]) * 1e-9
        return ts, att, body, k0

    def summary(self) -> dict[str, Any]:
        """The docs/design.md §13 keys plus mode, scenario, outcome, frames_sent, frames_lost, overruns,
        realtime_factor (simulated seconds per wall second) and the evaluation."""
        sc = self.scenario
        ts, att, body, k0 = self.flight_arrays()
        # the series' own spacing: one control period on the grid, finer where the loop is locked
        # to the IMU and the series follows the simulated clock's events
        sample_s = float(ts[-1] - ts[0]) / (ts.size - 1) if ts.size > 1 else self.period_s
        at_imp = self.extra.get("attitude_at_impact_rad")
        if at_imp is not None and ts.size:
            ts = np.append(ts, (self.impact_ns - self.series.t_ns[k0 or 0]) * 1e-9)
            att = np.vstack([att, np.asarray(at_imp)[None, :]])
        err = -np.degrees(att) if att.size else np.empty((0, 3))
        settle: dict[str, float | None] = (settle_ms(ts, err) if ts.size
                                           else {"5": None, "2": None, "1": None, "0.5": None})
        release_ns = round(sc.throw.release_s * 1e9)
        ctrl_ms = (self.series.t_ns[k0] - release_ns) / 1e6 if k0 is not None else None
        # roll and pitch only: what the landing needs (a momentum-limited throw may trade heading)
        settle_tilt: dict[str, float | None] = (settle_ms(ts, err[:, :2]) if ts.size
                                                else {"5": None, "2": None, "1": None, "0.5": None})
        out: dict[str, Any] = {
            "controller": self.controller,
            "scenario": sc.name,
            "mode": self.mode,
            "settle_ms": settle,
            "settle_tilt_ms": settle_tilt,
            "final_error_deg": float(np.max(np.abs(err[-1]))) if err.size else None,
            "impact_attitude_deg": [float(v) for v in np.degrees(at_imp)] if at_imp is not None else None,
            "peak_torque_nm": [float(v) for v in np.max(np.abs(body), axis=0)] if body.size else [0.0] * 3,
            "control_start_ms": ctrl_ms,
            "flight_ms": round(sc.throw.flight_s * 1e3, 3),
        }
        out.update(smoothness(body, sample_s, self.torque_limit_nm))
        if self.adaptive:
            # No external disturbance is injected in HIL (L = 0), so this is mean |L̂| after 0.7 s.
            n = len(ts) - (1 if at_imp is not None and ts.size else 0)
            lh = np.asarray(self.series.l_hat[k0:k0 + n]) if k0 is not None else np.empty((0, 3))
            after = lh[ts[:n] >= 0.7] if lh.size else lh
            out["disturbance_estimate_error"] = float(np.mean(np.abs(after))) if after.size else None
        out.update(self.evaluate(settle_tilt if sc.expect.settle_axes == "tilt" else settle, ctrl_ms))
        out.update({
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "frames_lost": self.frames_lost,
            "overruns": self.overruns,
            "realtime_factor": round(self.realtime_factor, 3),
            "sim_s": round(self.sim_s, 6),
            "wall_s": round(self.wall_s, 3),
        })
        if self.cpu_s > 0:
            cpu_factor = self.realtime_factor_cpu
            out["cpu_s"] = round(self.cpu_s, 4)
            out["realtime_factor_cpu"] = round(cpu_factor, 3) if cpu_factor is not None else None
        out.update({k: v for k, v in self.extra.items() if k != "attitude_at_impact_rad"})
        if self.mode != "lockstep":
            # a served flight's trajectory travels in its JSON (the serve process holds the series),
            # so it can be compared with the lockstep flight of the same throw
            out["trajectory_deg"] = self.trajectory_deg()
        return out

    def trajectory_deg(self, step_ms: float = TRAJECTORY_STEP_MS) -> list[list[float]]:
        """[t_ms since control start, roll, pitch, yaw (deg, truth)] every ``step_ms`` from control
        start to impact (the sample at or after each grid time): the same grid in every mode."""
        ts, att, _body, _k0 = self.flight_arrays()
        out: list[list[float]] = []
        if not ts.size:
            return out
        grid = np.arange(0.0, float(ts[-1]) + 1e-12, step_ms * 1e-3)
        idx = np.minimum(np.searchsorted(ts, grid - 1e-9, side="left"), ts.size - 1)
        deg = np.degrees(att[idx])
        for t, a in zip(grid, deg, strict=True):
            out.append([round(float(t) * 1e3, 3), round(float(a[0]), 4), round(float(a[1]), 4),
                        round(float(a[2]), 4)])
        return out

    def evaluate(self, settle: dict[str, float | None], ctrl_ms: float | None) -> dict[str, Any]:
        """Compare the run with the scenario's expectation (lands upright / faults to zero)."""
        sc, ex = self.scenario, self.scenario.expect
        period_ns = round(self.period_s * 1e9)
        k_fault = self._first(State.FAULT)
        t_fault = self.series.t_ns[k_fault] if k_fault is not None else None
        if t_fault is not None and t_fault > round(sc.run_s * 1e9):
            # A fault after the flight's end (impact + 50 ms; real-time runs may go on) is reported,
            # not judged: the scenario's outcome is about the flight.
            k_fault = t_fault = None
        at_imp = self.extra.get("attitude_at_impact_rad")
        why: list[str] = []
        res: dict[str, Any] = {"expected": ex.outcome, "expected_text": ex.describe()}
        if ex.outcome == "never_flies":
            if State.AIRBORNE in self.series.state:
                why.append("went AIRBORNE")
            last = self.last_nonzero_torque_frame_ns()
            if last is not None:
                why.append(f"non-zero torque frame at {last / 1e6:.1f} ms")
            said = self.fault_reason or str(self.extra.get("arm_refused", ""))
            res["refusal"] = said
            if ex.reason_contains not in said:
                why.append(f"fault / arm refusal {said!r} does not name {ex.reason_contains!r}")
            achieved = "never_flies" if not why else "failed"
        elif ex.outcome == "fault_zero_torque":
            t_inj = first_fault_ns(sc)
            assert t_inj is not None
            if t_fault is None:
                why.append("never entered FAULT")
            else:
                detect_ms = (t_fault - t_inj) / 1e6
                res["fault_detect_ms"] = round(detect_ms, 3)
                if detect_ms > ex.detect_ms:
                    why.append(f"FAULT {detect_ms:.1f} ms after injection (limit {ex.detect_ms:g} ms)")
                if detect_ms < 0:
                    why.append(f"FAULT {-detect_ms:.1f} ms before the injection ({self.fault_reason})")
                last = self.last_nonzero_torque_frame_ns()
                res["last_nonzero_torque_after_fault_ms"] = (
                    round((last - t_fault) / 1e6, 3) if last is not None and last >= t_fault else None)
                if last is not None and last > t_fault + period_ns:
                    why.append(f"non-zero torque frame {(last - t_fault) / 1e6:.1f} ms after FAULT")
                zero = self.applied_zero_ns(k_fault)
                res["applied_torque_zero_after_fault_ms"] = (
                    round((zero - t_fault) / 1e6, 3) if zero is not None else None)
            achieved = "fault_zero_torque" if not why else "failed"
        elif ex.outcome == "never_arms":
            armed = [k for k, st in enumerate(self.series.state) if st in (State.ARMED, State.AIRBORNE)]
            if armed:
                why.append(f"{State(self.series.state[armed[0]]).name} at "
                           f"{self.series.t_ns[armed[0]] / 1e6:.1f} ms")
            last = self.last_nonzero_torque_frame_ns()
            if last is not None:
                why.append(f"non-zero torque frame at {last / 1e6:.1f} ms")
            achieved = "never_arms" if not why else "failed"
        else:
            if t_fault is not None:
                why.append(f"FAULT at {t_fault / 1e6:.1f} ms: {self.fault_reason}")
            if ctrl_ms is None:
                why.append("never AIRBORNE")
            if at_imp is None:
                why.append("no impact within the run")
            else:
                tilt = max(abs(math.degrees(at_imp[0])), abs(math.degrees(at_imp[1])))
                res["impact_tilt_deg"] = round(tilt, 4)
                if tilt > ex.upright_deg:
                    why.append(f"|roll|,|pitch| {tilt:.2f} deg at impact (limit {ex.upright_deg:g})")
            s = settle.get(ex.settle_deg)
            if s is None:
                why.append(f"never inside {ex.settle_deg} deg")
            elif ctrl_ms is not None and s + ctrl_ms > ex.within_ms:
                why.append(f"inside {ex.settle_deg} deg {s + ctrl_ms:.0f} ms after release "
                           f"(limit {ex.within_ms:g})")
            achieved = ex.outcome if not why else "failed"
        res["outcome"] = achieved
        res["passed"] = not why
        res["why"] = "; ".join(why)
        res["fault_reason"] = self.fault_reason
        return res

    def last_nonzero_torque_frame_ns(self) -> int | None:
        """Time of the last torque command with a non-zero value seen on any bus (each motor's own
        protocol when :attr:`torque_frames` is known, else Set_Input_Torque)."""
        last = None
        tf = self.torque_frames
        for t, bus, arb, data in self.frame_log:
            if tf is not None:
                m = tf.motor(bus, arb, data)
                if m is None:
                    continue
                try:
                    if not is_zero_torque(m, arb, data):
                        last = t
                except ValueError:
                    continue
            elif arb & cs.CMD_MASK == cs.Cmd.SET_INPUT_TORQUE and len(data) >= 4:
                try:
                    v = cs.parse_input_torque(arb, data)
                except ValueError:
                    continue
                if v != 0.0:
                    last = t
        return last

    def applied_zero_ns(self, k_from: int | None) -> int | None:
        """First t ≥ series[k_from] from which the torque reaching the robot stays zero."""
        if k_from is None:
            return None
        ser = self.series
        zero_from = None
        for k in range(k_from, len(ser.t_ns)):
            if any(v != 0.0 for v in ser.applied_nm[k]):
                zero_from = None
            elif zero_from is None:
                zero_from = ser.t_ns[k]
        return zero_from


class Sniffer:
    """Logs every frame on each virtual channel with the simulated time of the drain.

    It reads the simulator's :class:`~hil.runners.rig.SimPort` of each channel, which sees every frame
    there in order (the firmware's, the simulated drivers', a flood's) — what one more
    ``VirtualBus`` listening on the channel would receive, without the per-frame copy into it.
    """

    def __init__(self, ports: Mapping[str, SimPort | LockstepChannel]) -> None:
        self.ports = ports
        self.log: list[tuple[int, str, int, bytes]] = []

    def drain(self, t_ns: int) -> None:
        log = self.log
        for name, port in self.ports.items():
            traffic = port.traffic
            if traffic:
                for arb, data in traffic:
                    log.append((t_ns, name, arb, data))
                traffic.clear()


def _max_sample_age_ms(ages_ns: list[int]) -> float | None:
    """The oldest sample an AIRBORNE step flew on (ms), None when it never flew."""
    return round(max(ages_ns) / 1e6, 3) if ages_ns else None


RecorderFactory = Callable[[Callable[[], int], Config, str], Recorder]


TRANSPORTS = ("lockstep", "virtual")
LOCKSTEP_TELEMETRY_RING = 16        # loop.telemetry_ring's lower bound


def record_scenario_overrides(recorder: FlightRecorder, sc: Scenario, cfg: Config, fw_cfg: Config) -> None:
    """``meta.json`` ``scenario_overrides``: what the scenario's ``[firmware]`` section changed in
    the config the flight was started with, as an overlay (firmware_py.config_overlay), so that
    ``agro replay --rerun --config FILE`` can fly FILE with the same changes."""
    base, flown = cfg.snapshot(), fw_cfg.snapshot()
    if base is None or flown is None or base == flown:
        return
    recorder.add_meta(SCENARIO_OVERRIDES_KEY, {"scenario": sc.name, "config": difference(base, flown)})


def run_lockstep(cfg: Config, sc: Scenario, controller: str, *, seed: int = 0,
                 recorder_factory: RecorderFactory | None = None,
                 progress: Callable[[float], None] | None = None, transport: str = "lockstep") -> HilResult:
    """Fly one scenario in lockstep.

    ``recorder_factory(clock.now_ns, cfg, law)`` builds the flight recorder (``--record``);
    ``progress(sim_seconds)`` is called every 50 ms of simulated time. ``transport``: "lockstep"
    (:class:`hil.runners.lockstep_bus.LockstepBus` nodes, frames stamped with the simulated clock) or
    "virtual" (the firmware on python-can ``virtual`` buses, the simulator on a :class:`SimPort`);
    both carry the same frames in the same order (tests/test_lockstep_bus.py).
    """
    if transport not in TRANSPORTS:
        raise ValueError(f"transport: expected one of {', '.join(TRANSPORTS)}, found {transport!r}")
    cpu0 = time.process_time()
    fw_cfg = sc.firmware_config(cfg)
    if recorder_factory is None and fw_cfg.loop.telemetry_ring > LOCKSTEP_TELEMETRY_RING:
        # Without a recorder nothing reads the ring, and the lockstep loop drains it after every
        # cycle anyway (TelemetryPump, no writer thread): it never holds more than one record, so
        # its size changes nothing but the start-up cost of 8192 CycleRecords (~30 ms a throw).
        fw_cfg = replace(fw_cfg, loop=replace(fw_cfg.loop, telemetry_ring=LOCKSTEP_TELEMETRY_RING))
    law = make_law(controller, fw_cfg)
    clock = SimClock(0)
    channels = unique_channels(cfg, "agro-hil")
    flooding = any(f.kind == "can_flood" for f in sc.faults)
    sim_buses: dict[str, can.BusABC]
    if transport == "lockstep":
        def stamp() -> float:
            return clock.now_ns() * 1e-9

        chans = {n: LockstepChannel(c) for n, c in channels.items()}
        fw_raw: dict[str, can.BusABC] = {n: ch.bus(stamp) for n, ch in chans.items()}
        sim_buses = {n: ch.bus(stamp) for n, ch in chans.items()}
        sniff = Sniffer(chans)
        flood: dict[str, can.BusABC] = {n: ch.bus(stamp) for n, ch in chans.items()} if flooding else {}
    else:
        fw_raw = {n: virtual_bus(c) for n, c in channels.items()}
        # The simulator's side of each channel (drivers + sniffer in one light node, see SimPort);
        # the firmware keeps real python-can virtual buses.
        ports = {n: SimPort(channels[n], n) for n in channels}
        sim_buses = dict(ports)
        sniff = Sniffer(ports)
        flood = {n: virtual_bus(c) for n, c in channels.items()} if flooding else {}
    fw_buses = {n: FaultyBus(b, n, seed * 1009 + i) for i, (n, b) in enumerate(fw_raw.items())}
    rig = MotorRig(cfg, sc, sim_buses, flood, seed=seed)
    link = MemoryLink(datagrams=not sc.imu.serial)      # serial: a byte stream, frames span chunks
    imu_rig = ImuRig(link.sim_end(), sc, rig.robot, seed)

    ser = FlightSeries()
    period_ns = round(1e9 / cfg.control.rate_hz)
    fw_box: list[Firmware] = []
    bus_faults = [(f, *fault_window_ns(sc, f)) for f in sc.faults
                  if f.kind in ("can_drop", "bus_off", "can_datagram")]
    next_progress = [0]
    ser_ages: list[int] = []          # the sample age each AIRBORNE step used (ns)

    def on_advance(t0: int, t1: int) -> None:
        fw = fw_box[0]
        r = rig.robot
        if fw.state is State.AIRBORNE:
            ser_ages.append(fw.imu_sample_age_ns)
        ser.t_ns.append(t0)
        ser.attitude_rad.append((r.state[0], r.state[1], r.state[2]))
        ser.rates_rad_s.append((r.state[3], r.state[4], r.state[5]))
        ser.state.append(int(fw.state))
        ser.body_cmd_nm.append((fw.body_nm[0], fw.body_nm[1], fw.body_nm[2]))
        ser.l_hat.append((fw.law_state.l_hat[0], fw.law_state.l_hat[1], fw.law_state.l_hat[2]))
        ser.fw_delta_rad.append((fw.delta_rad[0], fw.delta_rad[1]))
        for f, start, end in bus_faults:
            for name, b in fw_buses.items():
                if f.bus not in ("all", name):
                    continue
                if f.kind == "bus_off" and t0 >= start:
                    b.go_bus_off()
                elif f.kind == "can_drop":
                    b.drop_probability = f.probability if start <= t0 < end else 0.0
                elif f.kind == "can_datagram" and start <= t0 < end:
                    b.datagrams_due += f.frames_per_ms * (t1 - t0) // 1_000_000
        rig.advance(t0, t1)
        ser.applied_nm.append(tuple(rig.applied_nm))
        ser.wheel_speed_rad_s.append(tuple(r.wheel_speed_rad_s()))
        ser.delta_rad.append(tuple(r.delta_rad))
        imu_rig.tick(t1)
        sniff.drain(t0)
        if progress is not None and t1 >= next_progress[0]:
            next_progress[0] = t1 + 50_000_000
            progress(t1 * 1e-9)

    clock.on_advance = on_advance
    clock.next_event = imu_rig.sim.next_visible_ns     # the IMU-triggered loop jumps to the next frame
    recorder = recorder_factory(clock.now_ns, fw_cfg, controller) if recorder_factory is not None else None
    if isinstance(recorder, FlightRecorder):
        record_scenario_overrides(recorder, sc, cfg, fw_cfg)
    imu = MavlinkImu(fw_cfg.imu, transport=link.firmware_end(),
                     tap=recorder.mavlink if recorder is not None else None)
    # The firmware exactly as `agro run` wires it, with our buses and IMU link.
    fw = build_firmware(fw_cfg, clock, buses=fw_buses, imu=imu, recorder=recorder, law=law,
                        telemetry_thread=False)
    drivers = [d for d in fw.drivers if isinstance(d, CanAxesDriver)]
    fw_box.append(fw)
    fw.arm()
    n_cycles = math.ceil(sc.run_s * 1e9 / period_ns)
    wall0 = time.perf_counter()
    try:
        fw.run(max_cycles=n_cycles)
    finally:
        fw.shutdown()
    wall = time.perf_counter() - wall0
    sniff.drain(clock.now_ns())
    reason = fw.sm.fault_reason if hasattr(fw.sm, "fault_reason") else ""
    lost = sum(b.dropped_tx + b.dropped_rx + b.refused_tx for b in fw_buses.values())
    sent = len(sniff.log) + sum(b.dropped_tx for b in fw_buses.values())
    received_fw = sum(d.stats.frames_rx for d in drivers)
    extra: dict[str, Any] = {
        "attitude_at_impact_rad": rig.robot.attitude_at_impact_rad,
        "firmware_rx_frames": received_fw,
        "flood_frames": rig.flood_sent,
        "driver_garbage_frames": sum(d.stats.garbage_frames for d in drivers),
        "driver_unknown_frames": sum(d.stats.unknown_frames for d in drivers),
        "driver_receive_errors": sum(d.stats.receive_errors for d in drivers),
        "non_can_datagrams": sum(b.datagrams_raised for b in fw_buses.values()),
        "arm_refused": fw.arm_wait_text() if fw.sm.arm_pending else "",
        "imu": {"sent": imu_rig.sim.stats.sent, "dropped": imu_rig.sim.stats.dropped,
                "accepted": imu.stats.received, "invalid": imu.stats.invalid,
                "foreign": imu.stats.foreign, "duplicates": imu.stats.duplicates, "late": imu.stats.late,
                "seq_lost": imu.stats.seq_lost, "sim_foreign_sent": imu_rig.sim.stats.foreign_sent,
                "sim_duplicated": imu_rig.sim.stats.duplicated, "sim_reordered": imu_rig.sim.stats.reordered,
                "garbage": imu.stats.garbage, "bad_crc": imu.stats.bad_crc, "unknown": imu.stats.unknown,
                "timesyncs": imu.stats.timesyncs, "clock": imu.clock_source,
                "backlog_discarded_samples": imu.backlog_discarded_samples,
                "sim_backlog_frames": imu_rig.sim.stats.backlog_frames,
                "sim_ignored_commands": imu_rig.sim.stats.ignored_commands,
                "sample_age_ms_max_airborne": _max_sample_age_ms(ser_ages)},
        "peak_wheel_speed_rad_s": float(np.max(np.abs(np.asarray(ser.wheel_speed_rad_s))))
        if ser.wheel_speed_rad_s else 0.0,
        "seed": seed,
    }
    for group in (fw_buses, sim_buses, flood):
        for b in group.values():
            b.shutdown()
    return HilResult(scenario=sc, controller=controller, mode="lockstep", adaptive=law.adaptive,
                     period_s=period_ns * 1e-9, series=ser, frame_log=sniff.log, frames_sent=sent,
                     frames_received=len(sniff.log), frames_lost=lost, overruns=fw.stats.overruns,
                     wall_s=wall, sim_s=clock.now_ns() * 1e-9, fault_reason=reason, extra=extra,
                     torque_frames=TorqueFrames(cfg.motors),
                     torque_limit_nm=fw_cfg.robot.body_torque_limit_nm, cpu_s=time.process_time() - cpu0)
