"""``agro bench``: the benchmark suite (numbers for the report, never CI pass/fail).

Sections (``--only`` picks some; the JSON keeps every key, null for a skipped section):

- ``control``: wall time of one ``AttitudeLaw.step`` per law and arithmetic (float, and
  fixed where ``make_law`` builds a fixed-point law), over states drawn from the throw
  envelope (attitude ±45°, rates ±3 rad/s), each call timed with ``perf_counter_ns``
  with the cyclic GC off → ``control_step_us[law][arithmetic] = {p50, p99, max, n}``.
- ``loop``: the 1 kHz loop for 60 s (``--quick``: 2 s) → ``loop_period_error_us_p99``,
  ``loop_overruns`` and, measured in the same run, ``imu_to_can_latency_us_p99``;
  ``loop_setup`` says which setup flew it (see :func:`bench_loop`).
- ``lockstep``: the lockstep HIL's speed, simulated seconds per wall second →
  ``lockstep_realtime_factor``.
- ``montecarlo``: 10 000 throws × 1 s with :mod:`hil.montecarlo` on ``--workers`` processes
  → ``monte_carlo_10k_s`` (wall time for all laws together), ``monte_carlo_success``
  (per law: fraction with |roll|, |pitch| ≤ 1° at t = 1 s) and a PNG success map.

Distributions are reported as p50/p99/max (nearest rank). Targets (issue 6) are printed
next to the figures and copied into the JSON under ``targets``; missing one is not an error.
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

from firmware_py.commands.common import add_config_arg, config_from, print_json
from firmware_py.config import Config
from firmware_py.control import LAW_FACTORIES, make_law
from firmware_py.control.base import AttitudeLaw, Reference
from firmware_py.errors import AgroError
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
TORQUE_CMD = 0x00E  # ODrive CANSimple Set_Input_Torque (node_id << 5 | cmd)


class LatencyProbe:
    """IMU → CAN latency: IMU message handed to the link → first/last torque frame of the step using it.

    ``imu_written(t)`` is called when the IMU simulator has just written a sample into the
    firmware's link; ``torque_sent(t)`` for every Set_Input_Torque frame the firmware sends;
    ``step_boundary()`` between firmware steps. For each step that consumed a new sample the
    probe stores (first torque frame − sample written) and (last torque frame − sample written)
    into preallocated arrays. All times are CLOCK_MONOTONIC ns.
    """

    def __init__(self, capacity: int) -> None:
        self.first_ns = array("q", bytes(8 * capacity))
        self.last_ns = array("q", bytes(8 * capacity))
        self.n = 0
        self.capacity = capacity
        self._pending = -1     # write time of a sample no torque frame has answered yet
        self._active = -1      # the sample the current step answers
        self._first = -1
        self._last = -1

    def imu_written(self, t_ns: int) -> None:
        if self._pending < 0:
            self._pending = t_ns  # the oldest unanswered sample: the conservative choice

    def step_boundary(self) -> None:
        if self._active >= 0 and self._first >= 0 and self.n < self.capacity:
            self.first_ns[self.n] = self._first - self._active
            self.last_ns[self.n] = self._last - self._active
            self.n += 1
        self._active = self._pending
        self._pending = -1
        self._first = self._last = -1

    def torque_sent(self, t_ns: int) -> None:
        if self._active >= 0:
            if self._first < 0:
                self._first = t_ns
            self._last = t_ns


class _TxTimedBus(can.BusABC):
    """Pass-through bus that tells the probe when a torque frame left (after ``send`` returned)."""

    def __init__(self, bus: can.BusABC, probe: LatencyProbe) -> None:
        self._bus = bus
        self._probe = probe
        self._now = time.monotonic_ns
        self.channel_info = getattr(bus, "channel_info", "timed")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        if msg.arbitration_id & 0x1F == TORQUE_CMD:
            self._probe.torque_sent(self._now())

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._bus.recv(timeout), False

    def shutdown(self) -> None:
        self._bus.shutdown()

    def __getattr__(self, item: str) -> Any:
        return getattr(self._bus, item)


class _PacedClock:
    """Real time for the firmware: before each absolute sleep, the in-process world moves.

    ``sleep_until(d)`` runs ``on_advance(t_prev, d)`` (plant, simulated ODrives, IMU up to d,
    on the run clock: ns since ``origin``) and then sleeps on :class:`MonotonicClock` until d.
    The world's compute therefore eats into the firmware's slack; the deadline is still absolute.
    """

    def __init__(self, spin_us: int, on_advance: Callable[[int, int], None], probe: LatencyProbe) -> None:
        from firmware_py.clock import MonotonicClock

        self._mono = MonotonicClock(spin_us)
        self.now_ns = time.monotonic_ns
        self.origin_ns = time.monotonic_ns()
        self._last = 0
        self._on_advance = on_advance
        self._probe = probe

    def sleep_until(self, deadline_ns: int) -> None:
        t1 = deadline_ns - self.origin_ns
        if t1 > self._last:
            self._on_advance(self._last, t1)   # may write the next IMU sample (probe.imu_written)
            self._last = t1
        self._probe.step_boundary()            # the step that just ended is complete
        self._mono.sleep_until(deadline_ns)


def loop_inprocess(cfg: Config, duration_s: float, controller: str = "bs") -> Json:
    """The real firmware (``build_firmware``: ODrive drivers, MavlinkImu, Firmware.run) on CLOCK_MONOTONIC
    at 1 kHz against the HIL simulators *in the same process* (virtual CAN, in-memory MAVLink).

    Stand-in for the multi-process real-time HIL: the simulators' compute runs inside each period
    before the firmware's absolute sleep, and the IMU sample is written just before that sleep, so
    the IMU → CAN figure here is (remaining slack + one firmware step), not an asynchronous stream.
    Scenario: the paper throw dropped from high enough that the robot stays AIRBORNE (law running)
    for the whole run.
    """
    from drivers.mavlink_link import MemoryLink
    from firmware_py.assembly import build_firmware
    from firmware_py.control import make_law as _make_law
    from firmware_py.rt import apply_realtime
    from firmware_py.state_machine import State
    from hil.lockstep import unique_channel
    from hil.rig import ImuRig, MotorRig
    from hil.robot import Throw
    from hil.scenario import load_scenario

    motor_names = tuple(m.name for m in cfg.motors)
    sc = load_scenario("paper", motor_names=motor_names)
    fall_s = duration_s + 5.0
    sc = replace(sc, throw=Throw(release_s=0.05, height_m=0.5 * 9.80665 * fall_s ** 2, vz0_m_s=0.0))
    fw_cfg = sc.firmware_config(cfg)
    # AIRBORNE for the whole run (law active); count overruns instead of faulting on a burst.
    fw_cfg = replace(fw_cfg, state_machine=replace(fw_cfg.state_machine, airborne_timeout_s=fall_s + 5.0),
                     loop=replace(fw_cfg.loop, overrun_fault_count=1 << 40))
    n_cycles = math.ceil(duration_s * cfg.control.rate_hz)
    probe = LatencyProbe(n_cycles + 16)
    tag = unique_channel("agro-bench")
    channels = {b.name: f"{tag}-{b.name}" for b in cfg.can.buses}

    def vbus(name: str) -> can.BusABC:
        return can.Bus(interface="virtual", channel=channels[name], receive_own_messages=False)

    fw_raw = {n: vbus(n) for n in channels}
    sim_buses = {n: vbus(n) for n in channels}
    rig = MotorRig(cfg, sc, sim_buses, {}, seed=0)
    link = MemoryLink()
    imu_rig = ImuRig(link.sim_end(), sc, rig.robot, 0)
    now = time.monotonic_ns

    def on_advance(t0: int, t1: int) -> None:
        rig.advance(t0, t1)
        if imu_rig.tick(t1) > 0:
            probe.imu_written(now())

    clock = _PacedClock(cfg.loop.spin_us, on_advance, probe)
    from drivers.mavlink_imu import MavlinkImu

    imu = MavlinkImu(fw_cfg.imu, transport=link.firmware_end())
    buses = {n: _TxTimedBus(b, probe) for n, b in fw_raw.items()}
    fw = build_firmware(fw_cfg, clock, buses=buses, imu=imu, law=_make_law(controller, fw_cfg),
                        telemetry_thread=False, manage_gc=True)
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
    s = stats.summary()
    return {
        "loop_setup": "in-process simulators (firmware, simulated ODrives on python-can virtual buses, IMU "
                      "simulator over an in-memory MAVLink link, all in one process); the multi-process "
                      "real-time HIL was not used",
        "loop_realtime": rt_applied,
        "loop_final_state": State(state).name,
        "loop_cycles": s["cycles"],
        "loop_overruns": s["overruns"],
        "loop_period_error_us": s["period_error_us"],
        "loop_step_us": s["step_us"],
        "imu_to_can_latency_us": percentiles_us(probe.first_ns[:probe.n]),
        "imu_to_can_latency_last_frame_us": percentiles_us(probe.last_ns[:probe.n]),
        "imu_to_can_definition": "IMU simulator wrote the MAVLink sample into the firmware's link -> the "
                                 "first (and, separately, the last) Set_Input_Torque frame of the firmware "
                                 "step that consumed it left send()",
    }


def loop_fakes(cfg: Config, duration_s: float) -> Json:
    """The firmware's own cost plus the clock: :func:`firmware_py.loopbench.run_loop_benchmark`
    (in-process fake IMU and drivers, no bus, no simulator)."""
    from firmware_py.loopbench import run_loop_benchmark

    r = run_loop_benchmark(duration_s, cfg, law="bs", garbage=True)
    return {"duration_s": duration_s, "cycles": r["cycles"], "overruns": r["overruns"],
            "period_error_us": r["period_error_us"], "step_us": r["step_us"], "final_state": r["final_state"],
            "rt": r["rt"], "garbage": r["garbage"], "io": r["io"]}


def bench_loop(cfg: Config, duration_s: float, fakes_s: float, progress: Callable[[str], None]) -> Json:
    """1 kHz loop for ``duration_s``: period error, overruns, step time, IMU → CAN latency.

    Also ``loop_firmware_only``: ``fakes_s`` of the same loop with fake I/O (firmware + clock only).
    """
    progress(f"1 kHz loop for {duration_s:g} s (in-process simulators)")
    out = loop_inprocess(cfg, duration_s)
    out["loop_duration_s"] = duration_s
    pe = out["loop_period_error_us"]
    out["loop_period_error_us_p99"] = pe["p99"] if isinstance(pe, dict) else None
    lat = out["imu_to_can_latency_us"]
    out["imu_to_can_latency_us_p50"] = lat["p50"]
    out["imu_to_can_latency_us_p99"] = lat["p99"]
    if fakes_s > 0:
        progress(f"1 kHz loop for {fakes_s:g} s (fake I/O: firmware + clock only)")
        out["loop_firmware_only"] = loop_fakes(cfg, fakes_s)
    return out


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
        f"extrapolated linearly from {throws} throws",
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
    p.add_argument("--loop-seconds", type=float, default=None, metavar="S",
                   help="duration of the 1 kHz loop run (default 60, --quick 2)")
    add_config_arg(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = config_from(args)
    if args.workers < 1:
        raise ValueError(f"--workers: expected an integer >= 1, found {args.workers}")
    if args.mc_substeps < 1:
        raise ValueError(f"--mc-substeps: expected an integer >= 1, found {args.mc_substeps}")
    sections = tuple(args.only) if args.only else SECTIONS
    quick = bool(args.quick)
    loop_s = args.loop_seconds if args.loop_seconds is not None else (2.0 if quick else 60.0)
    if not (loop_s > 0 and math.isfinite(loop_s)):
        raise ValueError(f"--loop-seconds: expected a number > 0, found {loop_s}")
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
        result.update(bench_loop(cfg, loop_s, min(loop_s, 10.0), progress))
    if "lockstep" in sections:
        result.update(bench_lockstep(cfg, 1 if quick else 3, progress))
    if "montecarlo" in sections:
        result.update(bench_montecarlo(cfg, 500 if quick else 10_000, args.workers, plot_dir, progress,
                                       substeps=args.mc_substeps, check_throws=100 if quick else 500))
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
        lines.append(f"  IMU->CAN      {_fmt(r.get('imu_to_can_latency_us'))}   (target p99 < 300 us)")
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
    return "\n".join(lines)
