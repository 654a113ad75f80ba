"""``agro bench``: the benchmark suite (numbers for the report, never CI pass/fail).

Sections (``--only`` picks some; the JSON keeps every key, null for a skipped section):

- ``control``: wall time of one ``AttitudeLaw.step`` per law and arithmetic (float, and
  fixed where ``make_law`` builds a fixed-point law for ``control.arithmetic = "fixed"``),
  fed the closed-loop states of 8 random throws in time order (so L̂ and a min-time plan
  evolve as in flight), each call timed with ``perf_counter_ns`` with the cyclic GC off
  → ``control_step_us[law][arithmetic] = {p50, p99, max, n}`` (timer overhead reported).
- ``loop``: the 1 kHz firmware loop for 60 s (``--quick``: 2 s) against the real-time HIL —
  firmware, plant + simulated ODrives, IMU simulator as three processes in a private network
  namespace (:func:`loop_realtime`; needs root) — or, where that cannot run, against the same
  simulators in-process (:func:`loop_inprocess`); ``loop_setup`` says which. Gives
  ``loop_period_error_us_p99``, ``loop_overruns`` and, in the same run, IMU → CAN latency
  (``imu_to_can_latency_us_p99``, :class:`LatencyProbe`), plus two baselines: the loop with
  fake I/O (firmware + clock) and bare absolute-deadline sleeps (the machine's own stalls).
- ``lockstep``: :func:`hil.lockstep.run_lockstep` speed, simulated s per wall s →
  ``lockstep_realtime_factor`` (paper scenario, bs, median of 3 runs).
- ``montecarlo``: 10 000 throws × 1 s per law with :mod:`hil.montecarlo` on ``--workers``
  processes → ``monte_carlo_10k_s`` (wall time, all laws together), ``monte_carlo_success``
  (per law: fraction with |roll|, |pitch| ≤ 1° at t = 1 s) and a PNG success map.

Distributions are p50/p99/max (nearest rank). Targets are printed next to the
figures and copied into the JSON under ``targets``; missing one is never an error.
``python -m hil.commands.bench --realtime-child S`` is the namespace-side half of the loop
section (started by :func:`loop_realtime` under ``unshare -n``).
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.bus_wrapper import ForwardingBus
from drivers.imu import ImuSample, ImuSource
from drivers.protocols import TorqueFrames
from firmware_py.clock import Clock
from firmware_py.commands.common import add_config_arg, config_from, print_json
from firmware_py.config import Config
from firmware_py.control import LAW_FACTORIES, make_law
from firmware_py.control.base import AttitudeLaw, Reference
from firmware_py.errors import AgroError, ConfigError
from firmware_py.model import AxisModel

SECTIONS = ("control", "loop", "lockstep", "montecarlo")

TARGETS: dict[str, str] = {
    "control_step_us.float.p99": "< 50",
    "control_step_us.fixed.p99": "< 100",
    "loop_period_error_us_p99": "< 100",
    "loop_overruns": "== 0 in 60 s",
    "imu_to_can_latency_us_p99": "< 300",
    "lockstep_realtime_factor": ">= 5",
    "monte_carlo_10k_s": "< 20 (2 cores)",
}

Json = dict[str, Any]


# ------------------------------------------------------------- helpers ---
def percentiles_us(samples_ns: Sequence[int] | np.ndarray) -> Json:
    """p50/p99/max (nearest rank) of nanosecond samples, in µs; n = count."""
    a = np.sort(np.asarray(samples_ns, dtype=np.int64))
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}

    def rank(q: float) -> float:
        k = max(0, min(a.size - 1, math.ceil(q / 100.0 * a.size) - 1))
        return round(float(a[k]) / 1000.0, 3)

    return {"p50": rank(50), "p99": rank(99), "max": round(float(a[-1]) / 1000.0, 3), "n": int(a.size)}


class Progress:
    """One-line progress on stderr, only when stderr is a terminal."""

    def __init__(self) -> None:
        self.enabled = sys.stderr.isatty()

    def __call__(self, msg: str) -> None:
        if self.enabled:
            print(f"agro bench: {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------- control step ---
def flight_states(cfg: Config, law: str, throws: int = 8, seed: int = 0
                  ) -> tuple[list[list[float]], list[list[float]]]:
    """Realistic law inputs: the closed-loop states of ``throws`` random throws under ``law``.

    Flown by the batch simulator (attitude ±45°, rates ±3 rad/s, inertia ±20 %, 1 s each),
    returned throw after throw in time order as plain lists (what the loop hands a law), so
    stateful laws (L̂, a min-time plan) see the sequence they would see in flight.
    """
    from hil.montecarlo import batch_law_factories, sample_throws, simulate_batch

    name = law if law in batch_law_factories() else "bs"
    res = simulate_batch(cfg, name, sample_throws(throws, seed), duration_s=1.0, record=True)
    assert res.x_traj_rad is not None and res.w_traj_rad_s is not None
    x = np.transpose(res.x_traj_rad, (1, 0, 2)).reshape(-1, 3)
    w = np.transpose(res.w_traj_rad_s, (1, 0, 2)).reshape(-1, 3)
    return [list(map(float, r)) for r in x], [list(map(float, r)) for r in w]


def time_law_step(law: AttitudeLaw, model: AxisModel, xs: Sequence[Sequence[float]],
                  ws: Sequence[Sequence[float]], iters: int) -> array[int]:
    """ns per ``law.step`` call (timer read around each call), cycling through the states in order."""
    ref = Reference()
    st = law.new_state()
    out = [0.0, 0.0, 0.0]
    step = law.step
    clock = time.perf_counter_ns
    m = len(xs)
    for i in range(min(iters, 200)):  # warm up: caches, lazily built constants
        step(xs[i % m], ws[i % m], ref, model, st, out)
    st = law.new_state()
    samples = array("q", bytes(8 * iters))
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(iters):
            x, w = xs[i % m], ws[i % m]
            t0 = clock()
            step(x, w, ref, model, st, out)
            samples[i] = clock() - t0
    finally:
        if was_enabled:
            gc.enable()
    return samples


def timer_overhead_ns(iters: int = 20000) -> int:
    """Median cost of two back-to-back ``perf_counter_ns`` reads (included in every sample)."""
    clock = time.perf_counter_ns
    d = array("q", bytes(8 * iters))
    for i in range(iters):
        t0 = clock()
        d[i] = clock() - t0
    return int(np.median(np.asarray(d)))


def bench_control(cfg: Config, iters: int, progress: Callable[[str], None]) -> Json:
    """``control_step_us[law][arithmetic]``; fixed is null where the law has no fixed version."""
    model = AxisModel.nominal(cfg.robot)
    cfg_float = replace(cfg, control=replace(cfg.control, arithmetic="float"))
    cfg_fixed = replace(cfg, control=replace(cfg.control, arithmetic="fixed"))
    out: Json = {}
    notes: dict[str, str] = {}
    for name in LAW_FACTORIES:
        per: Json = {}
        float_law = make_law(name, cfg_float)
        xs, ws = flight_states(cfg, name)
        for arith, c in (("float", cfg_float), ("fixed", cfg_fixed)):
            try:
                law = make_law(name, c)
            except AgroError as exc:
                per[arith] = None
                notes[f"{name}.{arith}"] = str(exc)
                continue
            if arith == "fixed" and type(law) is type(float_law):
                per[arith] = None
                notes[f"{name}.{arith}"] = "make_law returned the float law"
                continue
            progress(f"control step {name}/{arith} ({iters} calls)")
            per[arith] = percentiles_us(time_law_step(law, model, xs, ws, iters))
            per[arith]["class"] = type(law).__name__
        out[name] = per
    return {"control_step_us": out, "control_step_timer_overhead_us": round(timer_overhead_ns() / 1000.0, 3),
            "control_step_inputs": "closed-loop states of 8 random throws x 1 s under the same law (batch "
                                   "simulator), in time order",
            "control_step_notes": notes}


# ------------------------------------------------------------- 1 kHz loop ---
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
    from hil.robot import Throw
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
    from hil.lockstep import unique_channels, virtual_bus
    from hil.rig import ImuRig, MotorRig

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
    """The firmware process of the real-time HIL (as hil.procs.firmware_main builds it: build_firmware,
    udp_multicast buses, MavlinkImu on UDP, Firmware.run on CLOCK_MONOTONIC), plus the latency probe."""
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
    """Inside the private namespace: plant + ODrives (hil.procs.plant_main), IMU (hil.procs.imu_main) and
    the probed firmware as three processes meeting at a common CLOCK_MONOTONIC origin."""
    import multiprocessing as mp

    from hil.netns import in_private_netns, setup_loopback
    from hil.procs import IMU_PORT, TRUTH_FIELDS, imu_main, plant_main, realtime_config
    from hil.realtime import run_children

    if not in_private_netns():
        raise AgroError("the real-time loop benchmark must run inside the private network namespace")
    setup_loopback()
    fw_cfg, sc = long_flight(cfg, duration_s)
    fw_cfg = realtime_config(fw_cfg, IMU_PORT)
    ctx = mp.get_context("fork")
    truth = ctx.Array("d", TRUTH_FIELDS)
    barrier = ctx.Barrier(3)
    done = ctx.Event()
    out: Any = ctx.Queue()
    t_start = time.monotonic_ns() + 1_000_000_000
    procs = [
        ctx.Process(target=plant_main, name="agro-bench-plant",
                    args=(fw_cfg, sc, t_start, duration_s, 0, truth, barrier, done, out)),
        ctx.Process(target=imu_main, name="agro-bench-imu",
                    args=(fw_cfg, sc, t_start, duration_s, 0, truth, IMU_PORT, barrier, done, out)),
        ctx.Process(target=_probed_firmware_main, name="agro-bench-firmware",
                    args=(fw_cfg, controller, t_start, duration_s, barrier, done, out)),
    ]
    results = run_children(procs, out, duration_s + 61.0, "real-time loop benchmark")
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
        **{k: v for k, v in fw.items() if k.startswith("imu_to_can_")},
    }


def loop_realtime(cfg_path: str | None, duration_s: float) -> tuple[Json | None, str]:
    """Run :func:`loop_realtime_child` under ``unshare -n`` (root only); (result, '') or (None, why not)."""
    import json
    import subprocess

    from hil.netns import ENV_MARK, can_create

    ok, why = can_create()
    if not ok:
        return None, why
    env = dict(os.environ)
    env[ENV_MARK] = "1"
    cmd = ["unshare", "-n", "--", sys.executable, "-m", "hil.commands.bench", "--realtime-child",
           str(duration_s)]
    if cfg_path:
        cmd += ["--config", cfg_path]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=duration_s + 120.0,
                           check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return None, f"real-time HIL child: {exc}"
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or [f"exit status {p.returncode}"])[-1]
        return None, f"real-time HIL child failed: {tail}"
    try:
        return json.loads(p.stdout), ""
    except ValueError:
        return None, "real-time HIL child printed no JSON"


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
    """The firmware's own cost plus the clock: :func:`hil.loopbench.run_loop_benchmark`
    (in-process fake IMU and drivers, no bus, no simulator)."""
    from hil.loopbench import run_loop_benchmark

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
    with fake I/O (firmware + clock only, :func:`hil.loopbench.run_loop_benchmark`), and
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
    ``IMU_DRIFT_PPM`` from ours (:mod:`hil.imu_latency`), with the shipped loop (``[loop]
    imu_trigger`` as configured: locked to the IMU) and, for comparison, the other mode. On the
    fixed grid the drift sweeps the sample's phase through the period: samples are doubled or
    skipped; locked to the IMU there are none. ``imu_to_can_latency_us_p99`` (the headline key)
    is the shipped loop's."""
    from hil.imu_latency import measure_imu_to_can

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


# --------------------------------------------------------------- lockstep ---
def bench_lockstep(cfg: Config, runs: int, progress: Callable[[str], None]) -> Json:
    """Simulated seconds per wall second of ``run_lockstep`` (paper scenario, bs), median of ``runs``."""
    from hil.lockstep import run_lockstep
    from hil.scenario import load_scenario

    motor_names = tuple(m.name for m in cfg.motors)
    factors: dict[str, list[float]] = {}
    for name in ("paper", "paper-realistic"):
        sc = load_scenario(name, motor_names=motor_names)
        for i in range(runs):
            progress(f"lockstep HIL {name} run {i + 1}/{runs}")
            res = run_lockstep(cfg, sc, "bs")
            factors.setdefault(name, []).append(res.realtime_factor)
    med = {k: round(float(np.median(v)), 3) for k, v in factors.items()}
    return {
        "lockstep_realtime_factor": med["paper"],
        "lockstep_realtime_factor_by_scenario": med,
        "lockstep_runs": runs,
        "lockstep_setup": "hil.lockstep.run_lockstep, controller bs, simulated s / wall s, median of runs",
    }


# ---------------------------------------------------------- monte carlo ---
def substep_check(cfg: Config, laws: Sequence[str], throws: int, substeps: int, reference: int = 10,
                  seed: int = 0) -> Json:
    """Per law: max |Δ final attitude| (rad) and success flips between ``substeps`` and ``reference``
    RK4 substeps, on the first ``throws`` throws of the same seeded set."""
    from hil.montecarlo import sample_throws, simulate_batch, success_mask

    th = sample_throws(throws, seed)
    out: Json = {}
    for law in laws:
        a = simulate_batch(cfg, law, th, substeps=substeps).x_final_rad
        b = simulate_batch(cfg, law, th, substeps=reference).x_final_rad
        out[law] = {"max_abs_diff_rad": float(np.max(np.abs(a - b))),
                    "success_flips": int(np.count_nonzero(success_mask(a) != success_mask(b)))}
    return {"throws": throws, "substeps": substeps, "reference_substeps": reference, "laws": out}


def bench_montecarlo(cfg: Config, throws: int, workers: int, plot_dir: Path | None,
                     progress: Callable[[str], None], seed: int = 0, substeps: int = 2,
                     check_throws: int = 500) -> Json:
    """10k throws x 1 s per law on ``workers`` processes; ``substeps`` RK4 steps per 1 ms period.

    Fewer substeps than the scalar simulator's 10 are used because the error allows it: RK4 at
    h = 0.5 ms on this smooth plant is below double rounding (pd/fl/abs: ≤ 1e-15 rad after 1 s);
    bs and mintime differ by ~1e-5 / 2e-4 rad, which is their sensitivity to rounding itself
    (the same size as 10 vs 20 substeps, or a 1e-15 rad change of the initial attitude).
    ``monte_carlo_substep_check`` re-measures this on ``check_throws`` throws in every run.
    """
    from hil.montecarlo import batch_law_factories, plot_success_map, run_monte_carlo

    laws = list(batch_law_factories())
    progress(f"Monte Carlo: {throws} throws x 1 s, laws {', '.join(laws)}, {workers} worker(s)")
    chunk = min(5000, math.ceil(throws / max(1, workers)))
    t0 = time.perf_counter()
    res = run_monte_carlo(cfg, laws, throws, seed=seed, duration_s=1.0, substeps=substeps, workers=workers,
                          chunk=chunk)
    wall = time.perf_counter() - t0
    png: str | None = None
    if plot_dir is not None:
        plot_dir.mkdir(parents=True, exist_ok=True)
        png = str(plot_dir / "montecarlo_success.png")
        progress(f"Monte Carlo: success map -> {png}")
        plot_success_map(res, png)
    check = None
    if check_throws > 0 and substeps != 10:
        progress(f"Monte Carlo: substep check, {substeps} vs 10 substeps, {min(check_throws, throws)} throws")
        check = substep_check(cfg, laws, min(check_throws, throws), substeps, seed=seed)
    scale = 10_000 / throws
    return {
        "monte_carlo_10k_s": round(wall * scale, 3),
        "monte_carlo_10k_s_method": "measured" if throws == 10_000 else
        f"upper bound: linear extrapolation from {throws} throws (small batches are dominated by the "
        "per-step overhead)",
        "monte_carlo_throws": throws,
        "monte_carlo_wall_s": round(wall, 3),
        "monte_carlo_s_per_law": {k: round(v, 3) for k, v in res.wall_s.items()},
        "monte_carlo_workers": res.workers,
        "monte_carlo_substeps": substeps,
        "monte_carlo_substep_check": check,
        "monte_carlo_seed": seed,
        "monte_carlo_success": {k: v["success"] for k, v in res.summary.items()},
        "monte_carlo_detail": res.summary,
        "monte_carlo_success_definition": "|roll| <= 1 deg and |pitch| <= 1 deg at t = 1 s (landing); yaw "
                                          "reported separately as yaw_within_tol",
        "monte_carlo_map_png": png,
    }


def bench_montecarlo_realistic(cfg: Config, throws: int, laws: Sequence[str], workers: int,
                               progress: Callable[[str], None], seed: int = 0) -> Json:
    """The same random throws flown by the firmware on the realistic robot (hil.montecarlo_real)."""
    from hil.montecarlo_real import run_realistic

    t0 = time.perf_counter()
    res = run_realistic(cfg, laws, throws, seed=seed, workers=workers, progress=progress)
    res["wall_s"] = round(time.perf_counter() - t0, 3)
    return {"monte_carlo_realistic": res}


# ------------------------------------------------------------ CLI glue ---
def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("bench", help="benchmarks: control step, 1 kHz loop, IMU->CAN latency, lockstep "
                                     "speed, Monte Carlo",
                       description="Measure the firmware's timing figures and the Monte Carlo success rate. "
                                   "Targets are printed for reference; missing one is never an error.")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.add_argument("--only", nargs="+", choices=SECTIONS, metavar="NAME",
                   help=f"run only these sections ({', '.join(SECTIONS)})")
    p.add_argument("--quick", action="store_true",
                   help="smoke run in seconds: fewer calls, 2 s loop, 500 throws (10k time extrapolated)")
    p.add_argument("--plot-dir", metavar="DIR", default=None,
                   help="write the Monte Carlo success map PNG here "
                        "(default: bench-results, none with --quick)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes for the Monte Carlo (default: min(2, CPUs))")
    p.add_argument("--mc-substeps", type=int, default=2, metavar="N",
                   help="Monte Carlo RK4 substeps per control period (default 2; checked against 10)")
    p.add_argument("--loop-setup", choices=("auto", "realtime", "inprocess"), default="auto",
                   help="what the 1 kHz loop flies against: the multi-process real-time HIL (needs root for "
                        "a private network namespace), in-process simulators, or auto (default)")
    p.add_argument("--loop-seconds", type=float, default=None, metavar="S",
                   help="duration of the 1 kHz loop run (default 60, --quick 2)")
    p.add_argument("--soak", type=float, default=None, metavar="MINUTES",
                   help="only a soak: served real-time throws back to back for MINUTES (agro hil serve + "
                        "agro run in a private network namespace, needs root)")
    add_config_arg(p)
    p.set_defaults(func=run)


def run_soak_cli(cfg: Config, args: argparse.Namespace) -> int:
    """``agro bench --soak MINUTES``: the namespace, then :func:`hil.soak.run_soak`."""
    from hil.netns import ensure_private_netns
    from hil.scenario import load_scenario
    from hil.soak import SOAK_SCENARIO, format_soak, run_soak

    if not (0.0 < args.soak <= 24 * 60):
        raise ConfigError(f"--soak: expected minutes in (0, 1440], found {args.soak:g}")
    ensure_private_netns(sys.argv[1:])
    sc = load_scenario(SOAK_SCENARIO, motor_names=tuple(m.name for m in cfg.motors))
    r = run_soak(args.config, sc, args.soak, cfg.control.rate_hz, cfg.loop.sched_priority)
    if args.json:
        print_json(r)
    else:
        print(format_soak(r))
    return 0


def run(args: argparse.Namespace) -> int:
    cfg = config_from(args)
    if args.soak is not None:
        return run_soak_cli(cfg, args)
    if args.workers < 1:
        raise ConfigError(f"--workers: expected an integer >= 1, found {args.workers}")
    if args.mc_substeps < 1:
        raise ConfigError(f"--mc-substeps: expected an integer >= 1, found {args.mc_substeps}")
    sections = tuple(args.only) if args.only else SECTIONS
    quick = bool(args.quick)
    loop_s = args.loop_seconds if args.loop_seconds is not None else (2.0 if quick else 60.0)
    if not (loop_s > 0 and math.isfinite(loop_s)):
        raise ConfigError(f"--loop-seconds: expected a number > 0, found {loop_s}")
    plot_dir = Path(args.plot_dir) if args.plot_dir else (None if quick else Path("bench-results"))
    progress = Progress()
    result: Json = {
        "quick": quick,
        "machine": {"cpus": os.cpu_count(), "loadavg_1min_start": round(os.getloadavg()[0], 2)},
        "sections": list(sections),
        "control_step_us": None,
        "loop_period_error_us_p99": None,
        "loop_overruns": None,
        "imu_to_can_latency_us_p99": None,
        "lockstep_realtime_factor": None,
        "monte_carlo_10k_s": None,
        "monte_carlo_success": None,
    }
    if "control" in sections:
        result.update(bench_control(cfg, 3000 if quick else 50_000, progress))
    if "loop" in sections:
        result.update(bench_loop(cfg, args.config, loop_s, min(loop_s, 10.0), args.loop_setup, progress))
    if "lockstep" in sections:
        result.update(bench_lockstep(cfg, 1 if quick else 3, progress))
    if "montecarlo" in sections:
        result.update(bench_montecarlo(cfg, 500 if quick else 10_000, args.workers, plot_dir, progress,
                                       substeps=args.mc_substeps, check_throws=100 if quick else 500))
        real_laws = tuple(dict.fromkeys(("bs", cfg.control.law) if quick
                                        else ("pd", "bs", "abs", cfg.control.law)))
        result.update(bench_montecarlo_realistic(cfg, 4 if quick else 40, real_laws, args.workers, progress))
    result["machine"]["loadavg_1min_end"] = round(os.getloadavg()[0], 2)
    result["targets"] = TARGETS
    if args.json:
        print_json(result)
    else:
        print(format_report(result))
    return 0


def _fmt(d: Any) -> str:
    if not isinstance(d, dict) or d.get("p50") is None:
        return "n/a"
    return f"p50 {d['p50']:.2f}  p99 {d['p99']:.2f}  max {d['max']:.2f} us"


def format_report(r: Json) -> str:
    lines: list[str] = []
    cs = r.get("control_step_us")
    if isinstance(cs, dict):
        lines.append(f"control step (timer overhead {r.get('control_step_timer_overhead_us')} us included; "
                     "target p99 < 50 us float, < 100 us fixed)")
        for law, per in cs.items():
            for arith in ("float", "fixed"):
                lines.append(f"  {law:<8} {arith:<6} {_fmt(per.get(arith))}")
    if r.get("loop_setup") is not None:
        lines.append(f"1 kHz loop, {r.get('loop_duration_s')} s ({r['loop_setup']})")
        lines.append(f"  period error  {_fmt(r.get('loop_period_error_us'))}   (target p99 < 100 us)")
        lines.append(f"  overruns      {r.get('loop_overruns')}   (target 0)")
        lines.append(f"  step time     {_fmt(r.get('loop_step_us'))}")
        lines.append(f"  IMU->CAN      {_fmt(r.get('imu_to_can_latency_us'))}   (HIL loop)")
        if r.get("imu_to_can_shipped_us") is not None:
            lines.append(f"  IMU->CAN, shipped loop ({r.get('imu_to_can_shipped_loop')}), IMU clock "
                         f"{r.get('imu_to_can_drift_ppm'):g} ppm: {_fmt(r.get('imu_to_can_shipped_us'))}"
                         f"   (target p99 < 300 us); doubled {r.get('imu_doubled_samples')}, skipped "
                         f"{r.get('imu_skipped_samples')} samples "
                         f"(grid: {r.get('imu_doubled_samples_grid')}, {r.get('imu_skipped_samples_grid')})")
        if r.get("imu_to_can_imu_trigger_us") is not None:
            lines.append(f"  IMU->CAN, in-process, loop on the 1 kHz grid:           "
                         f"{_fmt(r.get('imu_to_can_grid_us'))}")
            lines.append(f"  IMU->CAN, in-process, [loop] imu_trigger = true:        "
                         f"{_fmt(r.get('imu_to_can_imu_trigger_us'))}")
    if r.get("lockstep_realtime_factor") is not None:
        lines.append(f"lockstep HIL   {r['lockstep_realtime_factor']:.2f} x real time   (target >= 5)  "
                     f"[{r.get('lockstep_setup')}]")
    if r.get("monte_carlo_10k_s") is not None:
        lines.append(f"Monte Carlo    {r['monte_carlo_throws']} throws x 1 s, "
                     f"{r['monte_carlo_workers']} worker(s): 10k time {r['monte_carlo_10k_s']:.2f} s "
                     f"({r['monte_carlo_10k_s_method']}; target < 20 s)")
        for law, d in r["monte_carlo_detail"].items():
            lines.append(f"  {law:<8} success {d['success']:.2%}   "
                         f"yaw within 1 deg {d['yaw_within_tol']:.2%}   "
                         f"all axes {d['all_axes']:.2%}   ({r['monte_carlo_s_per_law'][law]:.2f} s)")
        if r.get("monte_carlo_map_png"):
            lines.append(f"  success map: {r['monte_carlo_map_png']}")
    if r.get("monte_carlo_realistic") is not None:
        from hil.montecarlo_real import format_realistic

        lines.append(f"Monte Carlo, realistic robot ({r['monte_carlo_realistic']['wall_s']:.1f} s)")
        lines += format_realistic(r["monte_carlo_realistic"])
    return "\n".join(lines)


def _realtime_child_main(argv: Sequence[str]) -> int:
    """``python -m hil.commands.bench --realtime-child S [--config F]``: run by :func:`loop_realtime`
    under ``unshare -n``; prints one JSON object."""
    ap = argparse.ArgumentParser(prog="hil.commands.bench")
    ap.add_argument("--realtime-child", type=float, required=True, metavar="S")
    add_config_arg(ap)
    a = ap.parse_args(argv)
    print_json(loop_realtime_child(config_from(a), a.realtime_child))
    return 0


if __name__ == "__main__":
    sys.exit(_realtime_child_main(sys.argv[1:]))
