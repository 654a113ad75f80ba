"""``agro run``: the firmware on the robot — buses, drivers, IMU, 1 kHz loop, flight log.

    agro run --config config/agro.toml [--arm] [--duration S] [--law NAME] [--no-rt] [--no-log]

Start-up order: config → CAN buses (one clear error line if one cannot be opened, e.g.
no SocketCAN here) → flight recorder (``log.dir``) → drivers + MAVLink IMU + law →
status thread → real-time setup of the main thread (SCHED_FIFO/mlockall/affinity, one
warning for what is not permitted) → ``fw.start()`` (IMU open, drivers' start-up requests)
→ loop. Everything slow or allocating happens before ``fw.start()``, and the drivers'
start-up window opens at the first cycle's receive, so nothing is judged against a window
that real-time set-up ate. The loop runs in the main thread; the status line (once a
second) comes from a normal-priority thread started before the RT setup.

``--duration S`` is wall-clock time from the start of the loop (a timer ends it), not a
cycle count: overruns do not stretch it.

Exit status: 0 for a clean run; :data:`EXIT_FAULT` (3) when the run stopped in FAULT or a
fault was latched while ARMED or AIRBORNE (even if cleared later); :data:`EXIT_NEVER_ARMED` (4)
when ``--arm`` was given and the run never armed (one stderr line names what it waited for);
2 for bad input (config, flags, a bus that cannot be opened, a MAVLink serial link whose load
check-config refuses — the same line); 130 for Ctrl-C before the loop runs.

SocketCAN: each bus gets its drivers' kernel receive filters, and the kernel's count of frames
its receive socket dropped (buffer full, ``rx_dropped``) is read once a second for the status
line and once at exit (never in the step); backends that cannot tell print nothing.

Closing lines: the loop counters (:meth:`LoopStats.one_line`), then the step split into its parts
(:meth:`StepParts.one_line`, p50/p99/max µs: ``mavlink_poll``, ``send``, ``capture``, ``telemetry``,
``compute``, ``drain.<bus>``; frames per step ``rx.<bus>`` / ``tx``) — the same figures as
``agro bench --only io``.

Signals: SIGINT/SIGTERM end the loop; on the way out every driver gets zero torque and
its axes go idle (``Firmware.shutdown``), then the counters are printed.
SIGUSR1 = arm (as ``--arm``: waits until IMU and drivers are up), SIGUSR2 = clear a
latched fault (honoured only when no fault cause remains). A GCS's MAVLink
COMPONENT_ARM_DISARM is honoured too.
"""

from __future__ import annotations

import argparse
import gc
import signal
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from types import FrameType
from typing import Any

from drivers.can_driver import CanAxesDriver
from drivers.timebase import NEVER_THRESHOLD_NS
from firmware_py.assembly import build_firmware, install_receive_filters, open_buses
from firmware_py.clock import MonotonicClock
from firmware_py.commands.common import add_config_arg, config_from, port_number, positive_float, run_duration
from firmware_py.control import LAW_FACTORIES, make_law
from firmware_py.firmware import Firmware
from firmware_py.live import DEFAULT_RATE_HZ, start_live_server
from firmware_py.mcap_log import LOG_FORMATS, export_flight
from firmware_py.rt import apply_realtime
from firmware_py.state_machine import FaultCode, State

GIL_SWITCH_S = 0.0005
EXIT_FAULT = 3      # stopped in FAULT, or a fault latched while ARMED/AIRBORNE
EXIT_NEVER_ARMED = 4  # --arm given, the run never reached ARMED (the reason on stderr)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("run", help="run the firmware (1 kHz loop) on the robot",
                       description="Run the flight firmware: CAN motor drivers, MAVLink IMU, 1 kHz loop. "
                                   "SIGUSR1 arms, SIGUSR2 clears a latched fault, SIGINT/SIGTERM stop "
                                   "(zero torque, axes idle).")
    add_config_arg(p)
    p.add_argument("--arm", action="store_true", help="arm as soon as IMU and drivers are up")
    p.add_argument("--duration", type=run_duration, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--law", choices=sorted(LAW_FACTORIES), default=None,
                   help="control law (default: control.law of the config)")
    p.add_argument("--no-rt", action="store_true", help="skip SCHED_FIFO / mlockall / CPU affinity")
    p.add_argument("--no-log", action="store_true", help="do not record the flight (log.dir)")
    p.add_argument("--log-dir", default=None, metavar="DIR", help="flight log root (default: log.dir)")
    p.add_argument("--foxglove", type=port_number, default=None, metavar="PORT",
                   help="live view: a Foxglove WebSocket server on PORT streaming the telemetry at "
                        "--foxglove-rate-hz, off the loop (needs the 'live' extra)")
    p.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                   help="address the live view listens on (default: %(default)s; 0.0.0.0 for a laptop "
                        "on the robot's network)")
    p.add_argument("--foxglove-rate-hz", type=positive_float, default=DEFAULT_RATE_HZ, metavar="HZ",
                   help="live view rate, at most 1000 (default: %(default)s)")
    p.add_argument("--log-format", choices=LOG_FORMATS, default="standard",
                   help="standard: can.log, mavlink.tlog, telemetry.csv, meta.json; mcap: those plus "
                        "flight.mcap (Foxglove, PlotJuggler), written after the run (default: standard)")
    p.set_defaults(func=run)


def fault_text(fw: Firmware) -> str:
    """'CODE: reason', plus for an invalid-IMU fault the IMU driver's detail (the frame window as it
    was when the fault latched; which field, value, limit). A stale IMU carries no window."""
    text = f"{FaultCode(fw.sm.fault_code).name}: {fw.sm.fault_reason}"
    if fw.sm.fault_code == FaultCode.IMU_INVALID:
        extra = fw.imu.fault_detail()
        if extra and extra != fw.sm.fault_reason:
            text += f" [{extra}]"
    return text


def _ms(ns: int) -> str:
    return f"{ns / 1e6:.2f} ms" if 0 <= ns < NEVER_THRESHOLD_NS else "none"


def imu_text(fw: Firmware) -> str:
    """'' or what the IMU link ignored: '  foreign 2/1: 120' (MAVLink: other systems on the link)."""
    text = fw.imu.foreign_text()
    return f"  {text}" if text else ""


def rx_dropped_by_bus(fw: Firmware) -> dict[str, int]:
    """Per CAN bus, the frames its receive socket lost (kernel count, SocketCAN only).

    Reads the kernel (one ``getsockopt`` per driver): call it at the status-line rate from the
    status thread or at exit, never from the step. Buses whose backend cannot tell are left out."""
    out: dict[str, int] = {}
    for d in fw.drivers:
        n = d.read_rx_dropped()
        if n is not None and isinstance(d, CanAxesDriver):
            out.setdefault(d.bus_name, n)     # one socket per bus
    return out


def rx_dropped_text(drops: Mapping[str, int]) -> str:
    """'rx_dropped 3 (can0 0, can1 3)', or '' when no bus can tell."""
    if not drops:
        return ""
    per_bus = ", ".join(f"{b} {n}" for b, n in drops.items())
    return f"rx_dropped {sum(drops.values())} ({per_bus})"


def clock_text(fw: Firmware) -> str:
    """How the sample age is known: 'timesync' (the autopilot answers TIMESYNC) or 'min-filter'."""
    return str(getattr(fw.imu, "clock_source", "receive time"))


def status_line(fw: Firmware, prev_updates: int, dt_s: float,
                rx_dropped: Mapping[str, int] | None = None) -> str:
    """One line: state (+ fault), IMU rate, sample age (autopilot time stamp) and receive → step
    delay, overruns, max |actuator torque| since last line, foreign MAVLink sources, and the
    kernel's receive drops per SocketCAN bus (``rx_dropped``, read by the caller)."""
    s = fw.state
    imu_hz = (fw.sample.updates - prev_updates) / dt_s if dt_s > 0 else 0.0
    fault = ""
    if s is State.FAULT:
        fault = f"  fault {fault_text(fw)}"
    elif fw.sm.arm_pending:
        blocker = fw.arm_blocker()
        why = fw.arm_wait_text()
        fault = (f"  (arm refused: {blocker})" if blocker
                 else f"  (arm pending: {why})" if why else "  (arm pending)")
    torque = fw.max_abs_torque_nm
    fw.max_abs_torque_nm = 0.0
    drops = rx_dropped_text(rx_dropped or {})
    # ages of the sample the last step used (current, not the worst since start)
    return (f"state {State(s).name:<8} imu {imu_hz:6.0f} Hz age {_ms(fw.imu_sample_age_ns)} "
            f"(rx→step {_ms(fw.imu_age_ns)}, {clock_text(fw)})  overruns {fw.stats.overruns}"
            f"  max torque {torque:6.2f} N·m" + (f"  {drops}" if drops else "") + imu_text(fw) + fault)


class StatusPrinter:
    """Prints :func:`status_line` once a second from a normal-priority daemon thread."""

    def __init__(self, fw: Firmware, interval_s: float = 1.0) -> None:
        self.fw = fw
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="agro-status", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        prev = self.fw.sample.updates
        t_prev = time.monotonic()
        imu = self.fw.imu
        while not self._stop.wait(self.interval_s):
            text = imu.take_lock_note()
            if text:
                print(text, flush=True)
            now = time.monotonic()
            line = status_line(self.fw, prev, now - t_prev, rx_dropped_by_bus(self.fw))
            prev, t_prev = self.fw.sample.updates, now
            print(line, flush=True)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def _install_signals(fw: Firmware, stop: threading.Event) -> dict[int, Any]:
    def on_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    def on_arm(signum: int, frame: FrameType | None) -> None:
        fw.arm()

    def on_clear(signum: int, frame: FrameType | None) -> None:
        fw.clear_fault()

    old: dict[int, Any] = {}
    for sig, handler in ((signal.SIGINT, on_stop), (signal.SIGTERM, on_stop), (signal.SIGUSR1, on_arm),
                         (signal.SIGUSR2, on_clear)):
        old[sig] = signal.signal(sig, handler)
    return old


def run(args: argparse.Namespace) -> int:
    cfg = config_from(args, build=True)          # refuses what check-config refuses, with its line
    law = make_law(args.law or cfg.control.law, cfg)
    clock = MonotonicClock(cfg.loop.spin_us)
    buses = open_buses(cfg)                       # BusError: one line from the CLI, exit 2
    recorder = None
    try:
        if not args.no_log:
            from drivers.flightlog import open_recorder

            recorder = open_recorder(cfg, args.log_dir, law=law.name, clock_now_ns=clock.now_ns)
        fw = build_firmware(cfg, clock, buses=buses, recorder=recorder, law=law, manage_gc=True)
        # the buses are opened here, not by build_firmware: install the kernel receive filters
        # (SocketCAN only) here too, or a foreign node's traffic reaches the loop
        install_receive_filters(buses, list(fw.drivers))
    except BaseException:
        for b in buses.values():
            b.shutdown()
        if recorder is not None:
            recorder.close()
        raise
    fw.on_shutdown.extend(b.shutdown for b in buses.values())
    stop_live = None
    live = None
    if args.foxglove is not None:
        try:
            live, stop_live = start_live_server(fw.ring, args.foxglove, args.foxglove_rate_hz,
                                                args.foxglove_host)
        except BaseException:
            fw.shutdown()
            raise
        print(f"agro run: live view on ws://{args.foxglove_host}:{args.foxglove} "
              f"({args.foxglove_rate_hz:g} Hz, Foxglove: Open connection)", flush=True)
    stop = threading.Event()
    old = _install_signals(fw, stop)
    status = StatusPrinter(fw)
    report = None
    switch_prev = sys.getswitchinterval()
    timer: threading.Timer | None = None
    try:
        status.start()                              # before RT: the thread keeps SCHED_OTHER
        # A busy helper thread (flight-log writer) can hold the GIL for a whole switch
        # interval (5 ms default) before the woken loop thread gets it: ask for a handover
        # after at most GIL_SWITCH_S instead.
        sys.setswitchinterval(GIL_SWITCH_S)
        if not args.no_rt:
            # before fw.start(): mlockall / SCHED_FIFO take hundreds of ms here
            report = apply_realtime(cfg.loop)
        fw.start()
        if report is not None:
            report.gc_frozen = gc.get_freeze_count()
            print(report.summary(), flush=True)
        if args.arm:
            fw.arm()
        print(f"agro run: law {law.name}, {cfg.control.rate_hz:g} Hz, {len(fw.drivers)} drivers; "
              f"SIGUSR1 arm, SIGUSR2 clear fault, Ctrl-C stop", flush=True)
        if args.duration is not None:
            timer = threading.Timer(args.duration, stop.set)
            timer.daemon = True
            timer.start()
        fw.run(stop=stop)
    finally:
        if timer is not None:
            timer.cancel()
        drops = rx_dropped_by_bus(fw)               # before shutdown closes the sockets
        fw.shutdown()                               # zero torque + idle on every axis, never raises
        status.stop()
        if stop_live is not None:
            stop_live()
            if live is not None:
                print(f"agro run: live view published {live.published} records", flush=True)
        sys.setswitchinterval(switch_prev)
        if report is not None:
            report.restore()
        for sig, h in old.items():
            signal.signal(sig, h)
    if args.log_format == "mcap" and recorder is not None and recorder.path is not None:
        write_flight_mcap(recorder.path)
    st = fw.stats
    print(f"agro run: stopped in state {State(fw.state).name}"
          + (f" (fault {fault_text(fw)})"
             if fw.state is State.FAULT else "") + imu_text(fw), flush=True)
    print(st.one_line(), flush=True)
    print(f"agro run: {fw.parts.one_line()}", flush=True)
    if drops:
        print(f"agro run: {rx_dropped_text(drops)}: frames lost to full CAN receive buffers", flush=True)
    if fw.exceptions:
        print(f"exceptions in the step: {fw.exceptions} (last: {fw.last_exception})", file=sys.stderr)
    return exit_status(fw, arm_requested=args.arm)


def write_flight_mcap(flight_dir: Path) -> None:
    """``--log-format mcap``: the closed flight as flight.mcap beside its files; a failure is one
    warning (the standard files are already written), never a lost exit status."""
    try:
        summary = export_flight(flight_dir)
    except (OSError, ValueError) as exc:
        print(f"agro run: warning: {flight_dir}: flight.mcap not written: {exc}", file=sys.stderr)
        return
    print(f"agro run: {summary.total} messages written to {summary.path}", flush=True)


def exit_status(fw: Firmware, arm_requested: bool = False) -> int:
    """0 for a clean run; :data:`EXIT_FAULT` when it stopped in FAULT or a fault latched while armed;
    :data:`EXIT_NEVER_ARMED` when ``--arm`` was asked for and ARMED was never reached. One stderr line
    names the reason."""
    sm = fw.sm
    if fw.state is State.FAULT:
        print(f"agro run: exit {EXIT_FAULT}: stopped in FAULT ({fault_text(fw)})", file=sys.stderr)
        return EXIT_FAULT
    if sm.armed_faults:
        print(f"agro run: exit {EXIT_FAULT}: {sm.armed_faults} fault(s) latched while armed "
              f"(first: {sm.first_armed_fault})", file=sys.stderr)
        return EXIT_FAULT
    if arm_requested and sm.arms == 0:
        why = fw.arm_wait_text() or "the arm request was withdrawn (disarm) before it could be honoured"
        print(f"agro run: exit {EXIT_NEVER_ARMED}: never armed: {why}", file=sys.stderr)
        return EXIT_NEVER_ARMED
    return 0
