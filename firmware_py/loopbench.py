"""Benchmark of the real-time loop (a figure for reports, never a test assertion).

:func:`run_loop_benchmark` runs the real :class:`~firmware_py.firmware.Firmware` on the
real :class:`~firmware_py.clock.MonotonicClock` for ``duration_s`` with the law running
(AIRBORNE the whole time), after :func:`~firmware_py.rt.apply_realtime` when ``rt``.
Default I/O is in-process: :class:`BenchImu` delivers a fresh sample every cycle and
:class:`BenchDriver` packs one 8-byte CANSimple Set_Input_Torque payload per axis with a
precompiled struct (no bus), so the figure is the firmware's own cost plus the clock.
Pass ``imu``/``drivers`` to measure with real drivers (e.g. over a virtual bus with the
simulators, from ``hil``; this module must not import it).

It also measures garbage: :func:`measure_garbage` runs windows of 10 000 steps with the
collector off and reports the net number of gc-tracked objects and of live memory blocks
(``sys.getallocatedblocks``) per window; both are ≈ 0 for a step that leaves nothing behind.
"""

from __future__ import annotations

import gc
import itertools
import math
import struct
import sys
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from drivers.imu import ImuSample, ImuSource, ImuStats
from drivers.motor import AxisFeedback, MotorDriver
from firmware_py.clock import MonotonicClock
from firmware_py.config import Config
from firmware_py.control import AttitudeLaw, make_law
from firmware_py.firmware import Firmware
from firmware_py.rt import apply_realtime
from firmware_py.state_machine import State

_F32_PAD = struct.Struct("<f4x")


class BenchImu(ImuSource):
    """A fresh attitude/rates/accel sample on every poll (a slow wobble, 0.3 g free fall)."""

    def __init__(self) -> None:
        self.stats = ImuStats()
        self._k = 0

    def open(self) -> None:
        pass

    def poll(self, now_ns: int, sample: ImuSample) -> int:
        self._k += 1
        ph = (self._k % 1000) * 0.006283185307179587    # 2π/1000 per cycle
        s = math.sin(ph)
        a = sample.attitude_rad
        a[0] = 0.2 * s
        a[1] = -0.2 * s
        a[2] = 0.05 * s
        r = sample.rates_rad_s
        r[0] = 1.2 * s
        r[1] = -1.2 * s
        r[2] = 0.3 * s
        acc = sample.accel_m_s2
        acc[0] = 0.0
        acc[1] = 0.0
        acc[2] = -0.5
        sample.attitude_rx_ns = now_ns
        sample.accel_rx_ns = now_ns
        sample.updates += 1
        self.stats.received += 1
        return 1

    def fault_reason(self) -> str:
        return ""

    def close(self) -> None:
        pass


class BenchDriver(MotorDriver):
    """Always ready; packs each axis' torque into a preallocated 8-byte frame payload."""

    def __init__(self, names: Sequence[str], pos_rad: Sequence[float] | None = None) -> None:
        self.names = tuple(names)
        self.feedback = tuple(AxisFeedback() for _ in self.names)
        for i, f in enumerate(self.feedback):
            f.vel_rx_ns = 0
            f.heartbeat_rx_ns = 0
            f.axis_state = 8
            if pos_rad is not None:
                f.pos_rad = pos_rad[i]
        self._bufs = tuple(bytearray(8) for _ in self.names)
        self.frames = 0

    def start(self, now_ns: int) -> None:
        pass

    @property
    def ready(self) -> bool:
        return True

    def poll(self, now_ns: int) -> int:
        return 0

    def send_torques(self, torques_nm: Sequence[float], now_ns: int) -> None:
        bufs = self._bufs
        for i in range(len(bufs)):
            _F32_PAD.pack_into(bufs[i], 0, torques_nm[i])
        self.frames += len(bufs)

    def fault_reason(self, now_ns: int) -> str:
        return ""

    def safe_stop(self) -> None:
        pass


def bench_io(cfg: Config) -> tuple[BenchImu, list[MotorDriver]]:
    """In-process IMU and one driver per (bus, protocol) group, steering at the nominal angles."""
    groups: dict[tuple[str, str], list[str]] = {}
    for m in cfg.motors:
        groups.setdefault((m.bus, m.protocol), []).append(m.name)
    d1, d2 = (math.radians(v) for v in cfg.robot.steer_deg)
    nominal = {"steer1": d1, "steer2": d2, "steer3": d1, "steer4": d2}
    drivers: list[MotorDriver] = [BenchDriver(names, [nominal.get(n, 0.0) for n in names])
                                  for names in groups.values()]
    return BenchImu(), drivers


def measure_garbage(fw: Firmware, steps: int = 10_000, windows: int = 3) -> dict[str, Any]:
    """Net allocation of ``fw.step()`` with the collector off, over consecutive windows of ``steps``.

    ``gc_tracked_net``: net gc-tracked objects (containers) created by ``steps`` steps
    (``gc.get_count()[0]`` counts allocations minus deallocations of tracked objects).
    ``allocated_blocks_net``: per window, the change of ``sys.getallocatedblocks()`` — every
    live object of any type (floats and ints included) is a block, so a leak of one object
    per step would show up as ≈ ``steps`` in every window. Measured after a warm-up of two
    telemetry rings (values held in preallocated slots are replaced once).
    (tracemalloc was tried too: its per-site accounting moves recycled floats between
    sites and showed ~27 kB/10k steps of apparent growth while the live block count
    stayed flat, so the block count is what is reported.)
    """
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for _ in range(2 * fw.ring.capacity + steps):
            fw.step()
        c0 = gc.get_count()[0]
        for _ in range(steps):
            fw.step()
        tracked_net = gc.get_count()[0] - c0
        blocks = [sys.getallocatedblocks()]
        for _ in range(windows):
            for _ in range(steps):
                fw.step()
            blocks.append(sys.getallocatedblocks())
    finally:
        if was_enabled:
            gc.enable()
    return {"steps": steps, "gc_tracked_net": tracked_net,
            "allocated_blocks_net": [b - a for a, b in itertools.pairwise(blocks)]}


def run_loop_benchmark(duration_s: float, cfg: Config, *, imu: ImuSource | None = None,
                       drivers: Sequence[MotorDriver] | None = None, law: AttitudeLaw | str | None = None,
                       rt: bool = True, garbage: bool = True) -> dict[str, Any]:
    """Run the loop for ``duration_s`` in real time (law active) and return its figures.

    Keys: duration_s, rate_hz, law, io, rt (what was applied), cycles, overruns,
    period_error_us / step_us / imu_age_us ({p50, p99, max}), final_state, garbage.
    """
    if not duration_s > 0:
        raise ValueError(f"duration_s: expected a number > 0, found {duration_s!r}")
    # Stay AIRBORNE for the whole run: the law, allocation and limits all execute.
    # An overrun burst would fault and stop the law; count overruns instead of faulting.
    bench_cfg = replace(cfg, state_machine=replace(cfg.state_machine, airborne_timeout_s=duration_s + 60.0,
                                                   arm_on_start=False),
                        loop=replace(cfg.loop, overrun_fault_count=1 << 40))
    io = "in-process fakes"
    if imu is None or drivers is None:
        f_imu, f_drv = bench_io(bench_cfg)
        imu = imu if imu is not None else f_imu
        drivers = drivers if drivers is not None else f_drv
    else:
        io = f"{type(imu).__name__} + {', '.join(sorted({type(d).__name__ for d in drivers}))}"
    the_law = law if isinstance(law, AttitudeLaw) else make_law(law or cfg.control.law, bench_cfg)
    n = max(1, round(duration_s * cfg.control.rate_hz))
    clock = MonotonicClock(cfg.loop.spin_us)
    fw = Firmware(bench_cfg, imu, drivers, clock, the_law, None, manage_gc=True,
                  stats_capacity=max(65536, n + 16))
    fw.start()
    frozen = gc.get_freeze_count()
    fw.arm()
    fw.step()
    fw.launch()
    fw.step()
    for _ in range(cfg.loop.telemetry_ring + 1000):   # warm-up: caches, ring slots filled once
        fw.step()
    garbage_report = measure_garbage(fw) if garbage else None
    fw.stats = type(fw.stats)(max(65536, n + 16))    # fresh counters for the timed run
    report = apply_realtime(cfg.loop) if rt else None
    rt_applied = report.as_dict() if report is not None else None
    try:
        stats = fw.run(max_cycles=n)
    finally:
        if report is not None:
            report.restore()
        state = fw.state
        fw.shutdown()
    out: dict[str, Any] = {
        "duration_s": duration_s,
        "rate_hz": cfg.control.rate_hz,
        "law": the_law.name,
        "io": io,
        "rt": rt_applied,
        "gc_frozen_objects": frozen,
        "final_state": State(state).name,
        "fault": fw.sm.fault_reason,
        **stats.summary(),
        "garbage": garbage_report,
    }
    return out
