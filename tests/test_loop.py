"""The loop under the simulated clock: exact cycle counts, deadlines on the k·period grid,
contiguous on_advance intervals, overrun counting and the overrun-burst fault. No timing
assertions: the real-time clock is only checked for ordering (never early)."""

from __future__ import annotations

import itertools
import threading
from dataclasses import replace

import numpy as np
import pytest

from firmware_py.clock import MonotonicClock, SimClock
from firmware_py.config import Config
from firmware_py.control import make_law
from firmware_py.firmware import Firmware
from firmware_py.state_machine import FaultCode, State
from firmware_py.stats import LoopStats
from tests.test_firmware_fakes import FakeDriver, FakeImu, make_rig


@pytest.fixture()
def cfg(cfg: Config) -> Config:
    """These tests are about the fixed-grid scheduler itself: pin it (the shipped config is IMU-locked)."""
    return replace(cfg, loop=replace(cfg.loop, imu_trigger=False))


def test_exact_cycle_count_grid_deadlines_and_contiguous_advances(cfg: Config) -> None:
    intervals: list[tuple[int, int]] = []
    start = 123_456_789
    fw, imu, hubs, steer, _ = make_rig(cfg)
    clock = SimClock(start, lambda t0, t1: intervals.append((t0, t1)))
    fw.clock = clock
    stats = fw.run(max_cycles=250)
    period = fw.period_ns
    assert period == 1_000_000
    assert stats.cycles == 250 and fw.cycle == 250 and imu.polls == 250
    assert [t for t, _ in hubs.sent] == [start + k * period for k in range(250)]
    assert [t for t, _ in steer.sent] == [start + k * period for k in range(250)]
    # on_advance covers [start, last step) without gaps or overlaps, one period at a time
    assert intervals == [(start + k * period, start + (k + 1) * period) for k in range(249)]
    assert stats.overruns == 0 and stats.max_period_error_ns == 0
    assert clock.now_ns() == start + 249 * period


def test_period_follows_the_configured_rate(cfg: Config) -> None:
    c = replace(cfg, control=replace(cfg.control, rate_hz=400.0))
    fw, _imu, hubs, _steer, _clock = make_rig(c)
    fw.run(max_cycles=5)
    assert [t for t, _ in hubs.sent] == [k * 2_500_000 for k in range(5)]


def test_consecutive_runs_continue_the_same_grid(cfg: Config) -> None:
    intervals: list[tuple[int, int]] = []
    fw, _imu, hubs, _steer, _ = make_rig(cfg)
    fw.clock = SimClock(0, lambda t0, t1: intervals.append((t0, t1)))
    fw.run(max_cycles=3)
    fw.run(max_cycles=2)
    fw.run(max_cycles=1)
    assert [t for t, _ in hubs.sent] == [k * fw.period_ns for k in range(6)]
    assert intervals == [(k * fw.period_ns, (k + 1) * fw.period_ns) for k in range(5)]
    assert fw.stats.cycles == 6 and fw.stats.overruns == 0


def test_a_pause_between_runs_realigns_without_counting_overruns(cfg: Config) -> None:
    fw, _imu, hubs, _steer, clock = make_rig(cfg)
    fw.run(max_cycles=2)
    clock.advance(int(3.5 * fw.period_ns))     # time passes outside the loop
    fw.run(max_cycles=2)
    assert [t for t, _ in hubs.sent] == [k * fw.period_ns for k in (0, 1, 5, 6)]
    assert fw.stats.overruns == 0


def test_stop_event_ends_the_run(cfg: Config) -> None:
    stop = threading.Event()
    calls = []

    def on_advance(t0: int, t1: int) -> None:
        calls.append(t1)
        if len(calls) == 9:
            stop.set()

    fw, _imu, hubs, _steer, _ = make_rig(cfg)
    fw.clock = SimClock(0, on_advance)
    stats = fw.run(stop=stop)
    assert stats.cycles == 10     # cycle 0 + 9 advances, the stop is seen before cycle 10
    assert len(hubs.sent) == 10


def test_overruns_are_counted_and_missed_grid_points_skipped(cfg: Config) -> None:
    fw, _imu, hubs, _steer, clock = make_rig(cfg)
    period = fw.period_ns
    burn = {3: int(1.5 * period), 7: int(2.2 * period)}   # compute time in cycles 3 and 7

    def on_send(now_ns: int) -> None:
        k = len(hubs.sent)
        if k in burn:
            clock.advance(burn[k])

    hubs.on_send = on_send
    stats = fw.run(max_cycles=12)
    times = [t for t, _ in hubs.sent]
    # step 3 (at 3 P) ends at 4.5 P: grid point 4 missed, next step at 5 P; step 7 (at 8 P)
    # ends at 10.2 P: grid points 9 and 10 missed, next at 11 P.
    assert times == [k * period for k in (0, 1, 2, 3, 5, 6, 7, 8, 11, 12, 13, 14)]
    assert stats.overruns == 3 and stats.overrun_cycles == 2 and stats.max_consecutive_overruns == 1
    assert stats.max_step_ns == int(2.2 * period)
    assert fw.state is State.IDLE   # isolated overruns are no fault


def _late_cycles_to_fault(period: int, step: int, bound: int, min_cycles: int) -> int:
    """Independent count: steps of ``step`` ns on a grid of ``period`` ns (step in (P, 2P): each
    misses one deadline, the next starts 2P after the last); the run of late steps is measured from
    one period before the first one ended, and faults once it is longer than ``bound`` and has
    ``min_cycles`` steps."""
    assert period < step < 2 * period
    first_end = step
    k = 1
    while True:
        end = first_end + (k - 1) * 2 * period
        if k >= min_cycles and end - (first_end - period) > bound:
            return k
        k += 1


def test_overrun_burst_faults_with_zero_frames_in_the_same_cycle(cfg: Config) -> None:
    fw, _imu, hubs, steer, clock = make_rig(cfg)
    period = fw.period_ns
    n = _late_cycles_to_fault(period, period + period // 2, round(cfg.imu.max_age_ms * 1e6),
                              max(2, cfg.loop.overrun_fault_count))
    fw.arm()
    fw.run(max_cycles=1)
    fw.launch()
    fw.run(max_cycles=1)
    assert fw.state is State.AIRBORNE
    slow = {"on": True}

    def on_send(now_ns: int) -> None:
        if slow["on"]:
            clock.advance(period + period // 2)

    hubs.on_send = on_send
    sent_before = len(hubs.sent)
    fw.run(max_cycles=n - 1)
    assert fw.stats.consecutive_overruns == n - 1
    assert fw.state is State.AIRBORNE       # late cycles, but not yet behind for longer than the bound
    fw.run(max_cycles=1)
    assert fw.stats.consecutive_overruns == n
    assert fw.state is State.FAULT and fw.sm.fault_code is FaultCode.OVERRUN
    assert "imu.max_age_ms" in fw.sm.fault_reason and "slowest part " in fw.sm.fault_reason
    # the n-th slow cycle sent its torque, then the burst was detected and zero went out
    frames = hubs.sent[sent_before:]
    assert not all(v == 0.0 for v in frames[n - 1][1])
    assert frames[-1][1] == (0.0,) * 4 and steer.sent[-1][1] == (0.0,) * 4
    slow["on"] = False
    fw.run(max_cycles=2)
    assert fw.state is State.FAULT       # latched
    fw.clear_fault()
    fw.run(max_cycles=1)
    assert fw.state is State.IDLE


def _airborne_rig(cfg: Config) -> tuple[Firmware, FakeDriver, SimClock]:
    """The fake rig armed and launched, one cycle each: (firmware, hub driver, clock)."""
    fw, _imu, hubs, _steer, clock = make_rig(cfg)
    fw.arm()
    fw.run(max_cycles=1)
    fw.launch()
    fw.run(max_cycles=1)
    return fw, hubs, clock


def test_a_single_late_cycle_is_no_fault_however_long(cfg: Config) -> None:
    """One step far longer than imu.max_age_ms (a stall) is a late cycle, not an OVERRUN: the next
    step is on time again and the estimator integrates the real dt."""
    fw, hubs, clock = _airborne_rig(cfg)
    period = fw.period_ns
    once = {"left": 1}
    stall = 3 * round(cfg.imu.max_age_ms * 1e6) // period * period

    def on_send(now_ns: int) -> None:
        if once["left"]:
            once["left"] -= 1
            clock.advance(stall)

    hubs.on_send = on_send
    fw.run(max_cycles=3)
    # the step ended stall after its deadline: the grid points in (its deadline, its end) are missed
    assert fw.stats.overrun_cycles == 1 and fw.stats.overruns == stall // period - 1
    assert fw.sm.fault_code is not FaultCode.OVERRUN


def test_overrun_fault_names_the_part_that_took_the_time(cfg: Config) -> None:
    """The slow part is the torque send (real time burnt in the fake driver's send): the fault text
    names ``send``."""
    import time

    fw, hubs, clock = _airborne_rig(cfg)
    period = fw.period_ns

    def on_send(now_ns: int) -> None:
        t_end = time.perf_counter_ns() + 2_000_000      # 2 ms of real time inside send
        while time.perf_counter_ns() < t_end:
            pass
        clock.advance(period + period // 2)

    hubs.on_send = on_send
    fw.run(max_cycles=20)
    assert fw.sm.fault_code is FaultCode.OVERRUN
    assert "slowest part send:" in fw.sm.fault_reason, fw.sm.fault_reason


def test_monotonic_clock_never_returns_early(cfg: Config) -> None:
    class LoggingClock(MonotonicClock):
        def __init__(self) -> None:
            super().__init__(spin_us=100)
            self.log: list[tuple[int, int]] = []     # (deadline, time at return)

        def sleep_until(self, deadline_ns: int) -> None:
            super().sleep_until(deadline_ns)
            self.log.append((deadline_ns, self.now_ns()))

    clock = LoggingClock()
    assert clock.has_abs_sleep
    imu = FakeImu()
    hubs = FakeDriver([m.name for m in cfg.motors_by_role("hub")])
    steer = FakeDriver([m.name for m in cfg.motors_by_role("steer")], [0.785, -0.785, 0.785, -0.785])
    c = replace(cfg, control=replace(cfg.control, rate_hz=2000.0))
    fw = Firmware(c, imu, [hubs, steer], clock, make_law("bs", c))
    stats = fw.run(max_cycles=30)
    assert stats.cycles == 30 and len(clock.log) == 30
    d0 = clock.log[0][0]
    ks = [(d - d0) / fw.period_ns for d, _ in clock.log]
    # deadlines on the absolute grid d0 + k·period, k strictly increasing (overruns skip points)
    assert all(k == int(k) for k in ks) and all(b > a for a, b in itertools.pairwise(ks))
    assert all(t >= d for d, t in clock.log)       # never early
    deadline = clock.now_ns() + 300_000
    clock.sleep_until(deadline)
    assert clock.now_ns() >= deadline
    clock.sleep_until(0)   # long past: returns at once


def test_sim_clock_rejects_negative_advance_and_ignores_past_deadlines() -> None:
    calls: list[tuple[int, int]] = []
    c = SimClock(100, lambda a, b: calls.append((a, b)))
    c.sleep_until(50)
    c.sleep_until(100)
    assert c.now_ns() == 100 and calls == []
    c.advance(7)
    assert calls == [(100, 107)]
    with pytest.raises(ValueError, match="dt_ns"):
        c.advance(-1)


# --------------------------------------------------------------- stats ---
def test_stats_percentiles_match_numpy_nearest_rank() -> None:
    rng = np.random.default_rng(3)
    s = LoopStats(capacity=1000)
    err = rng.integers(0, 300_000, 1000)
    step = rng.integers(1_000, 50_000, 1000)
    age = rng.integers(0, 2_000_000, 1000)
    for e, st, a in zip(err, step, age, strict=True):
        s.record(int(e), int(st), int(a))
    out = s.summary()
    for key, arr in (("period_error_us", err), ("step_us", step), ("imu_age_us", age)):
        d = out[key]
        assert isinstance(d, dict)
        for q in (50, 99):
            want = float(np.percentile(arr, q, method="inverted_cdf")) / 1000.0
            assert d[f"p{q}"] == pytest.approx(want, abs=1e-3)
        assert d["max"] == pytest.approx(arr.max() / 1000.0, abs=1e-3)


def test_stats_ring_keeps_the_last_window_but_max_of_the_whole_run() -> None:
    s = LoopStats(capacity=10)
    s.record(999_000, 5, 0)           # early spike, later overwritten in the ring
    for _ in range(20):
        s.record(1_000, 5, 1 << 62)   # IMU never delivered
    out = s.summary()
    assert out["cycles"] == 21 and out["window_cycles"] == 10
    pe = out["period_error_us"]
    assert isinstance(pe, dict) and pe["p99"] == 1.0 and pe["max"] == 999.0
    assert out["imu_age_us"] is None
    assert "imu age n/a" in s.one_line()
