"""Benchmark of the real-time loop (a figure for reports, never a test assertion).

:func:`run_loop_benchmark` runs the real :class:`~firmware_py.firmware.Firmware` on the
real :class:`~firmware_py.clock.MonotonicClock` for ``duration_s`` with the law running
(AIRBORNE the whole time), after :func:`~firmware_py.rt.apply_realtime` when ``rt``.
Default I/O is in-process (:func:`hil.robot.sim_io.sim_io`): the simulated IMU delivers a fresh
sample once per IMU period of the monotonic clock (what the loop, fixed grid or locked to the
IMU, steps on) and the simulated drivers pack one 8-byte CANSimple Set_Input_Torque payload
per axis with a precompiled struct (no bus), so the figure is the firmware's own cost plus the
clock. Pass ``imu``/``drivers`` to measure with real drivers (e.g. over a virtual bus with the
simulators).

It also measures garbage: :func:`measure_garbage` runs windows of 10 000 steps with the
collector off and reports the net number of gc-tracked objects and of live memory blocks
(``sys.getallocatedblocks``) per window; both are ≈ 0 for a step that leaves nothing behind.
"""

from __future__ import annotations

import gc
import itertools
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

from drivers.imu import ImuSource
from drivers.motor import MotorDriver
from firmware_py.clock import MonotonicClock
from firmware_py.config import Config
from firmware_py.control import AttitudeLaw, make_law
from firmware_py.firmware import Firmware
from firmware_py.rt import apply_realtime
from firmware_py.state_machine import State
from hil.robot.sim_io import sim_io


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
                       rt: bool = True, garbage: bool = True,
                       attach: Callable[[Firmware], Callable[[], None]] | None = None) -> dict[str, Any]:
    """Run the loop for ``duration_s`` in real time (law active) and return its figures.

    ``attach(fw)``, when given, is called after the warm-up, just before the timed run, and
    returns the function that detaches it afterwards (e.g. a live view reading the ring).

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
        f_imu, f_drv = sim_io(bench_cfg)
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
    detach = attach(fw) if attach is not None else None
    try:
        stats = fw.run(max_cycles=n)
    finally:
        if detach is not None:
            detach()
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
