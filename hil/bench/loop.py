"""``agro bench`` section ``loop``: the 1 kHz firmware loop, its baselines and IMU → CAN latency.

The harness: :class:`LatencyProbe` (IMU sample → first torque frame, on the transmit side of the
bus), :class:`ProbedImu`, the in-process run (:func:`loop_inprocess`: the real firmware on
CLOCK_MONOTONIC against the HIL simulators in the same process), the real-time run
(:func:`loop_realtime`: firmware, plant + simulated ODrives and IMU simulator as three processes
in a private network namespace) and its namespace-side half, the child entry point
``python -m hil.bench.loop --realtime-child S [--config F]`` (:func:`loop_realtime_child`,
prints one JSON object), plus the fake-I/O and clock-only baselines and the IMU-trigger
comparison (:func:`bench_imu_trigger`). :func:`bench_loop` runs them all and returns the
section's keys."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import can
import numpy as np

from drivers.bus_wrapper import ForwardingBus
from drivers.imu import ImuSample, ImuSource
from drivers.protocols import TorqueFrames
from firmware_py.clock import Clock
from firmware_py.commands.common import add_config_arg, config_from, print_json
from firmware_py.config import Config
from firmware_py.errors import AgroError
from hil.bench.common import Json, percentiles_us, run_json_child, run_rig

IMU_TO_CAN_DEFINITION = (
    "sample instant (the IMU simulator's time stamp t_k: it samples and sends at t_k on the shared "
    "CLOCK_MONOTONIC run clock) -> the first (and, separately, the last) Set_Input_Torque frame of the "
    "firmware step that consumed that sample returned from send(); samples superseded before any step "
    "read them carry no effect and are not counted")


class LatencyProbe:
    """IMU → CAN latency per consumed sample, into preallocated arrays (CLOCK_MONOTONIC ns).

    ``sample_consumed(t_sample, t_poll)``: the firmware's poll at t_poll just took a new sample
    whose instant is t_sample; every torque frame from now until the next consumed sample carries
    its effect. ``torque_sent(t)``: a Set_Input_Torque frame left at t. Stored per sample: first
    frame − t_sample, last frame − t_sample, and the split of the first into the wait for the poll
    (t_poll − t_sample) and the firmware's own poll → first frame time.
    """

    def __init__(self, capacity: int) -> None:
        self.first_ns = array("q", bytes(8 * capacity))
        self.last_ns = array("q", bytes(8 * capacity))
        self.wait_ns = array("q", bytes(8 * capacity))
        self.n = 0
        self.capacity = capacity
        self._sample = -1
        self._poll = -1
        self._first = -1
        self._last = -1

    def _close(self) -> None:
        if self._sample >= 0 and self._first >= 0 and self.n < self.capacity:
            self.first_ns[self.n] = self._first - self._sample
            self.last_ns[self.n] = self._last - self._sample
            self.wait_ns[self.n] = self._poll - self._sample
            self.n += 1

    def sample_consumed(self, t_sample_ns: int, t_poll_ns: int) -> None:
        self._close()
        self._sample = t_sample_ns
        self._poll = t_poll_ns
        self._first = self._last = -1

    def torque_sent(self, t_ns: int) -> None:
        if self._sample >= 0:
            if self._first < 0:
                self._first = t_ns
            self._last = t_ns

    def finish(self) -> None:
        self._close()
        self._sample = -1

    def summary(self) -> Json:
        n = self.n
        first = np.asarray(self.first_ns[:n], dtype=np.int64)
        wait = np.asarray(self.wait_ns[:n], dtype=np.int64)
        return {"imu_to_can_latency_us": percentiles_us(first),
                "imu_to_can_latency_last_frame_us": percentiles_us(self.last_ns[:n]),
                "imu_to_can_wait_for_poll_us": percentiles_us(wait),
                "imu_to_can_poll_to_frame_us": percentiles_us(first - wait),
                "imu_to_can_definition": IMU_TO_CAN_DEFINITION}


class ProbedImu(ImuSource):
    """Pass-through IMU source that tells the probe when a poll delivered a new attitude sample.

    The sample instant is ``origin_ns + attitude_boot_ms · 1e6``: the HIL IMU simulator stamps
    ``time_boot_ms`` = its sample time t_k on the run clock (boot at t = 0, t_k on whole ms at 1 kHz).
    """

    def __init__(self, inner: ImuSource, probe: LatencyProbe, origin_ns: int) -> None:
        self.inner = inner
        self.stats = inner.stats
        self.probe = probe
        self.origin_ns = origin_ns
        self._last_ms = -1
        self._now = time.monotonic_ns

    def open(self) -> None:
        self.inner.open()

    def poll(self, now_ns: int, sample: ImuSample) -> int:
        n = self.inner.poll(now_ns, sample)
        ms = sample.attitude_boot_ms
        if n and ms != self._last_ms and sample.updates > 0:
            self._last_ms = ms
            self.probe.sample_consumed(self.origin_ns + ms * 1_000_000, self._now())
        return n

    def fault_reason(self) -> str:
        return self.inner.fault_reason()

    def close(self) -> None:
        self.inner.close()


class _TxTimedBus(ForwardingBus):
    """Pass-through bus that tells the probe when a torque frame (a configured motor's torque
    command, :class:`drivers.protocols.TorqueFrames`) left (after ``send`` returned)."""

    def __init__(self, bus: can.BusABC, probe: LatencyProbe, torque: TorqueFrames, name: str) -> None:
        super().__init__(bus, getattr(bus, "channel_info", "timed"))
        self._probe = probe
        self._now = time.monotonic_ns
        self._torque = torque
        self._name = name

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        t = self._now()
        if self._torque.is_torque(self._name, msg.arbitration_id, msg.data):
            self._probe.torque_sent(t)


def long_flight(cfg: Config, duration_s: float) -> tuple[Config, Any]:
    """The paper scenario dropped from high enough to stay AIRBORNE (law running) for ``duration_s``,
    and a firmware config that neither times the flight out nor faults on an overrun burst (overruns
    are counted instead)."""
    from hil.robot.body import Throw
    from hil.scenario import load_scenario

    sc = load_scenario("paper", motor_names=tuple(m.name for m in cfg.motors))
    fall_s = duration_s + 5.0
    sc = replace(sc, throw=Throw(release_s=0.05, height_m=0.5 * 9.80665 * fall_s ** 2, vz0_m_s=0.0))
    fw_cfg = sc.firmware_config(cfg)
    fw_cfg = replace(fw_cfg, state_machine=replace(fw_cfg.state_machine, airborne_timeout_s=fall_s + 5.0),
                     loop=replace(fw_cfg.loop, overrun_fault_count=1 << 40))
    return fw_cfg, sc


class _PacedClock(Clock):
    """Real time for the firmware: before each absolute sleep, the in-process world moves.

    ``sleep_until(d)`` runs ``on_advance(t_prev, d)`` (plant, simulated ODrives, IMU up to d,
    on the run clock: ns since ``origin``) and then sleeps on :class:`MonotonicClock` until d.
    The world's compute therefore eats into the firmware's slack; the deadline is still absolute.
    """

    now_ns: Callable[[], int]

    def __init__(self, spin_us: int, on_advance: Callable[[int, int], None]) -> None:
        from firmware_py.clock import MonotonicClock

        self._mono = MonotonicClock(spin_us)
        self.now_ns = time.monotonic_ns
        self.origin_ns = time.monotonic_ns()
        self._last = 0
        self._on_advance = on_advance

    def sleep_until(self, deadline_ns: int) -> None:
        t1 = deadline_ns - self.origin_ns
        if t1 > self._last:
            self._on_advance(self._last, t1)
            self._last = t1
        self._mono.sleep_until(deadline_ns)


def loop_inprocess(cfg: Config, duration_s: float, controller: str = "bs") -> Json:
    """The real firmware (``build_firmware``: ODrive drivers, MavlinkImu, Firmware.run) on CLOCK_MONOTONIC
    at 1 kHz against the HIL simulators *in the same process* (virtual CAN, in-memory MAVLink).

    Fallback for the multi-process real-time HIL: the simulators' compute runs inside each period
    before the firmware's absolute sleep; the IMU sample for t_{k+1} is computed ahead and read at
    t_{k+1}, so IMU → CAN here is the firmware's own poll-to-send time, without the arrival phase.
    """
    from drivers.mavlink_imu import MavlinkImu
    from drivers.mavlink_link import MemoryLink
    from firmware_py.assembly import build_firmware
    from firmware_py.rt import apply_realtime
    from firmware_py.state_machine import State
    from hil.runners.lockstep import unique_channels, virtual_bus
    from hil.runners.rig import ImuRig, MotorRig

    fw_cfg, sc = long_flight(cfg, duration_s)
    n_cycles = math.ceil(duration_s * cfg.control.rate_hz)
    probe = LatencyProbe(n_cycles + 16)
    channels = unique_channels(cfg, "agro-bench")
    fw_raw = {n: virtual_bus(c) for n, c in channels.items()}
    sim_buses = {n: virtual_bus(c) for n, c in channels.items()}
    rig = MotorRig(fw_cfg, sc, sim_buses, {}, seed=0)
    link = MemoryLink()
    imu_rig = ImuRig(link.sim_end(), sc, rig.robot, 0)

    def on_advance(t0: int, t1: int) -> None:
        rig.advance(t0, t1)
        imu_rig.tick(t1)

    clock = _PacedClock(cfg.loop.spin_us, on_advance)
    imu = ProbedImu(MavlinkImu(fw_cfg.imu, transport=link.firmware_end()), probe, clock.origin_ns)
    torque = TorqueFrames(fw_cfg.motors)
    buses = {n: _TxTimedBus(b, probe, torque, n) for n, b in fw_raw.items()}
    fw = build_firmware(fw_cfg, clock, buses=buses, imu=imu, law=controller, telemetry_thread=False,
                        manage_gc=True)
    fw.arm()
    rt = apply_realtime(cfg.loop)
    rt_applied = rt.as_dict()
    try:
        stats = fw.run(max_cycles=n_cycles)
    finally:
        rt.restore()
        state = fw.state
        fw.shutdown()
        for b in (*fw_raw.values(), *sim_buses.values()):
            b.shutdown()
    probe.finish()
    s = stats.summary()
    return {
        "loop_setup": "in-process simulators (firmware, simulated ODrives on python-can virtual buses "
                      "and the IMU simulator over an in-memory MAVLink link, all in one process); NOT "
                      "the multi-process real-time HIL",
        "loop_realtime": rt_applied,
        "loop_final_state": State(state).name,
        "loop_cycles": s["cycles"],
        "loop_overruns": s["overruns"],
        "loop_period_error_us": s["period_error_us"],
        "loop_step_us": s["step_us"],
        **probe.summary(),
    }


# -------------------------------------------------- real-time HIL (processes) ---
def _probed_firmware_main(cfg: Config, controller: str, t_start_ns: int, duration_s: float, barrier: Any,
                          done: Any, out: Any) -> None:
    """The firmware process of the real-time HIL (as hil.runners.procs.firmware_main builds it:
    build_firmware, udp_multicast buses, MavlinkImu on UDP, Firmware.run on CLOCK_MONOTONIC), plus the
    latency probe."""
    import traceback

    try:
        from drivers.can_bus import open_bus
        from drivers.mavlink_imu import MavlinkImu
        from firmware_py.assembly import build_firmware
        from firmware_py.clock import MonotonicClock
        from firmware_py.rt import apply_realtime
        from firmware_py.state_machine import State

        n = math.ceil(duration_s * cfg.control.rate_hz)
        probe = LatencyProbe(n + 16)
        torque = TorqueFrames(cfg.motors)
        buses = {b.name: _TxTimedBus(open_bus(b.uri, b.bitrate), probe, torque, b.name)
                 for b in cfg.can.buses}
        clock = MonotonicClock(cfg.loop.spin_us)
        imu = ProbedImu(MavlinkImu(cfg.imu), probe, t_start_ns)
        fw = build_firmware(cfg, clock, buses=buses, imu=imu, law=controller, telemetry_thread=False,
                            manage_gc=True)
        fw.arm()
        rt = apply_realtime(cfg.loop)
        rt_applied = rt.as_dict()
        barrier.wait(timeout=30)
        MonotonicClock(200).sleep_until(t_start_ns)
        fw.start()
        stats = fw.run(max_cycles=n)
        done.set()
        probe.finish()
        state = fw.state
        s = stats.summary()
        fw.shutdown()
        out.put({"role": "firmware", "rt": rt_applied, "final_state": State(state).name,
                 "fault_reason": fw.sm.fault_reason, "cycles": s["cycles"], "overruns": s["overruns"],
                 "period_error_us": s["period_error_us"], "step_us": s["step_us"],
                 "imu_age_us": s["imu_age_us"], "imu": imu.stats.as_dict(), **probe.summary()})
    except BaseException:
        done.set()
        out.put({"role": "firmware", "error": traceback.format_exc()})


def loop_realtime_child(cfg: Config, duration_s: float, controller: str = "bs") -> Json:
    """Inside the private namespace: plant + ODrives (hil.runners.procs.plant_main), IMU
    (hil.runners.procs.imu_main) and the probed firmware as three processes meeting at a common
    CLOCK_MONOTONIC origin."""
    from hil.runners.netns import in_private_netns, setup_loopback
    from hil.runners.procs import IMU_PORT, realtime_config

    if not in_private_netns():
        raise AgroError("the real-time loop benchmark must run inside the private network namespace")
    setup_loopback()
    fw_cfg, sc = long_flight(cfg, duration_s)
    fw_cfg = realtime_config(fw_cfg, IMU_PORT)
    results = run_rig(fw_cfg, sc, duration_s, _probed_firmware_main,
                      lambda t0, barrier, done, out: (fw_cfg, controller, t0, duration_s, barrier, done, out),
                      "agro-bench", "real-time loop benchmark")
    fw = results["firmware"]
    return {
        "loop_setup": "real-time HIL: firmware, plant + simulated ODrives, and IMU simulator as three "
                      "processes (python-can udp_multicast CAN and MAVLink/UDP on lo, private network "
                      "namespace)",
        "loop_realtime": fw["rt"],
        "loop_final_state": fw["final_state"],
        "loop_fault_reason": fw["fault_reason"],
        "loop_cycles": fw["cycles"],
        "loop_overruns": fw["overruns"],
        "loop_period_error_us": fw["period_error_us"],
        "loop_step_us": fw["step_us"],
        "loop_imu_age_us": fw["imu_age_us"],
        "loop_imu_stats": fw["imu"],
        "loop_plant_late_ticks": results["plant"].get("late_ticks"),
        "loop_rig_realtime": {"plant": results["plant"].get("rt"), "imu": results["imu"].get("rt")},
        **{k: v for k, v in fw.items() if k.startswith("imu_to_can_")},
    }


def loop_realtime(cfg_path: str | None, duration_s: float) -> tuple[Json | None, str]:
    """Run :func:`loop_realtime_child` under ``unshare -n`` (root only); (result, '') or (None, why not)."""

    from hil.runners.netns import ENV_MARK, can_create

    ok, why = can_create()
    if not ok:
        return None, why
    env = dict(os.environ)
    env[ENV_MARK] = "1"
    cmd = ["unshare", "-n", "--", sys.executable, "-m", "hil.bench.loop", "--realtime-child",
           str(duration_s)]
    if cfg_path:
        cmd += ["--config", cfg_path]
    return run_json_child(cmd, env, duration_s + 120.0, "real-time HIL child")


def loop_clock_only(cfg: Config, duration_s: float) -> Json:
    """Baseline: the same absolute-deadline sleep (MonotonicClock, same real-time hygiene) with no work.

    What the machine itself allows: stalls seen here (a VM's steal time, an interrupt storm) are
    not the firmware's doing and bound every loop figure above.
    """
    from firmware_py.clock import MonotonicClock
    from firmware_py.rt import apply_realtime

    n = max(1, math.ceil(duration_s * cfg.control.rate_hz))
    period = round(1e9 / cfg.control.rate_hz)
    late = array("q", bytes(8 * n))
    clock = MonotonicClock(cfg.loop.spin_us)
    now = time.monotonic_ns
    rt = apply_realtime(cfg.loop)
    applied = rt.as_dict()
    try:
        t0 = now() + period
        for k in range(n):
            d = t0 + k * period
            clock.sleep_until(d)
            late[k] = now() - d
    finally:
        rt.restore()
    a = np.asarray(late, dtype=np.int64)
    return {"duration_s": duration_s, "rt": applied, "period_error_us": percentiles_us(a),
            "wakeups_later_than_period": int(np.count_nonzero(a > period))}


def loop_fakes(cfg: Config, duration_s: float) -> Json:
    """The firmware's own cost plus the clock: :func:`hil.bench.firmware_loop.run_loop_benchmark`
    (in-process fake IMU and drivers, no bus, no simulator)."""
    from hil.bench.firmware_loop import run_loop_benchmark

    r = run_loop_benchmark(duration_s, cfg, law="bs", garbage=True)
    return {"duration_s": duration_s, "cycles": r["cycles"], "overruns": r["overruns"],
            "period_error_us": r["period_error_us"], "step_us": r["step_us"], "final_state": r["final_state"],
            "rt": r["rt"], "garbage": r["garbage"], "io": r["io"]}


def bench_loop(cfg: Config, cfg_path: str | None, duration_s: float, fakes_s: float, setup: str,
               progress: Callable[[str], None]) -> Json:
    """1 kHz loop for ``duration_s``: period error, overruns, step time, IMU → CAN latency.

    ``setup``: "realtime" (multi-process real-time HIL in a private namespace), "inprocess"
    (:func:`loop_inprocess`), or "auto" (real time when it can run here, else in-process, and
    ``loop_realtime_unavailable`` says why). Also ``loop_firmware_only``: ``fakes_s`` of the loop
    with fake I/O (firmware + clock only, :func:`hil.bench.firmware_loop.run_loop_benchmark`), and
    ``loop_clock_only``: ``fakes_s`` of bare absolute-deadline sleeps (the machine's own baseline).
    """
    out: Json | None = None
    why = "not requested (--loop-setup inprocess)"
    if setup in ("auto", "realtime"):
        progress(f"1 kHz loop for {duration_s:g} s against the real-time HIL (3 processes, private netns)")
        out, why = loop_realtime(cfg_path, duration_s)
        if out is None and setup == "realtime":
            raise AgroError(f"--loop-setup realtime: {why}")
    if out is None:
        progress(f"1 kHz loop for {duration_s:g} s (in-process simulators)")
        out = loop_inprocess(cfg, duration_s)
        out["loop_realtime_unavailable"] = why
    out["loop_duration_s"] = duration_s
    pe = out["loop_period_error_us"]
    out["loop_period_error_us_p99"] = pe["p99"] if isinstance(pe, dict) else None
    lat = out["imu_to_can_latency_us"]
    out["imu_to_can_latency_us_p50"] = lat["p50"]
    out["imu_to_can_latency_us_p99"] = lat["p99"]
    out["imu_to_can_hil_latency_us_p99"] = lat["p99"]
    if fakes_s > 0:
        progress(f"1 kHz loop for {fakes_s:g} s (fake I/O: firmware + clock only)")
        out["loop_firmware_only"] = loop_fakes(cfg, fakes_s)
        progress(f"1 kHz clock-only baseline for {fakes_s:g} s (no work: the machine's own stalls)")
        out["loop_clock_only"] = loop_clock_only(cfg, fakes_s)
        out.update(bench_imu_trigger(cfg, fakes_s, progress))
    return out


IMU_DRIFT_PPM = 50.0     # an autopilot's crystal against the companion computer's


def bench_imu_trigger(cfg: Config, seconds: float, progress: Callable[[str], None]) -> Json:
    """IMU → CAN latency over a real-time MAVLink/UDP IMU at 1 kHz whose clock drifts
    ``IMU_DRIFT_PPM`` from ours (:mod:`hil.bench.imu_latency`), with the shipped loop (``[loop]
    imu_trigger`` as configured: locked to the IMU) and, for comparison, the other mode. On the
    fixed grid the drift sweeps the sample's phase through the period: samples are doubled or
    skipped; locked to the IMU there are none. ``imu_to_can_latency_us_p99`` (the headline key)
    is the shipped loop's."""
    from hil.bench.imu_latency import measure_imu_to_can

    progress(f"IMU -> CAN for {seconds:g} s each, IMU clock {IMU_DRIFT_PPM:g} ppm fast: shipped loop "
             f"(imu_trigger = {str(cfg.loop.imu_trigger).lower()}), then the other mode")
    shipped = measure_imu_to_can(cfg, imu_trigger=cfg.loop.imu_trigger, seconds=seconds,
                                 drift_ppm=IMU_DRIFT_PPM)
    other = measure_imu_to_can(cfg, imu_trigger=not cfg.loop.imu_trigger, seconds=seconds,
                               drift_ppm=IMU_DRIFT_PPM)
    grid, trig = (other, shipped) if cfg.loop.imu_trigger else (shipped, other)
    return {"imu_to_can_grid_us": grid["first_frame_us"], "imu_to_can_imu_trigger_us": trig["first_frame_us"],
            "imu_to_can_imu_trigger_last_frame_us": trig["last_frame_us"],
            "imu_to_can_latency_us_p99_imu_trigger": trig["first_frame_us"]["p99"],
            "imu_to_can_drift_ppm": IMU_DRIFT_PPM,
            "imu_to_can_shipped_loop": "imu_trigger" if cfg.loop.imu_trigger else "grid",
            "imu_to_can_shipped_us": shipped["first_frame_us"],
            "imu_to_can_latency_us_p99": shipped["first_frame_us"]["p99"],
            "imu_doubled_samples": shipped["doubled_samples"],
            "imu_skipped_samples": shipped["skipped_samples"],
            "imu_doubled_samples_grid": grid["doubled_samples"],
            "imu_skipped_samples_grid": grid["skipped_samples"],
            "imu_to_can_state": shipped["state"], "imu_to_can_fault": shipped["fault_reason"]}


def _realtime_child_main(argv: Sequence[str]) -> int:
    """``python -m hil.bench.loop --realtime-child S [--config F]``: run by :func:`loop_realtime`
    under ``unshare -n``; prints one JSON object."""
    ap = argparse.ArgumentParser(prog="hil.bench.loop")
    ap.add_argument("--realtime-child", type=float, required=True, metavar="S")
    add_config_arg(ap)
    a = ap.parse_args(argv)
    print_json(loop_realtime_child(config_from(a), a.realtime_child))
    return 0


if __name__ == "__main__":
    sys.exit(_realtime_child_main(sys.argv[1:]))
