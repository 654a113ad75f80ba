"""The loop around the cycle: when :meth:`Firmware.step` runs, the GC policy, where telemetry goes.

Two schedulers call the cycle (``loop.imu_trigger`` picks one; docs/design.md §7):

- :class:`GridLoop`, the fixed grid: absolute deadlines t_k = start + k·period (period =
  1/control.rate_hz, integer ns) through the injected :class:`~firmware_py.clock.Clock`, never a
  relative sleep. A step that ends after t_{k+1} is an overrun; the missed grid points are
  skipped (counted) so the loop stays phase-locked to the grid.
- :class:`ImuTriggeredLoop`: a step as soon as a new IMU attitude sample has arrived; the fixed
  rate is only the watchdog (1.5 periods after the previous step's start).

Both hand each step's timing to the cycle's :meth:`~LoopCycle.count_deadline` (an overrun burst,
``loop.overrun_fault_count`` consecutive overrunning cycles, is a fault of the cycle: zero torque
at once) and to the loop statistics. ``run(n); run(m)`` is exactly ``run(n + m)`` for both.

:class:`GcPolicy` is ``Firmware(manage_gc=True)``: freeze the start-up heap, no cyclic collection
while ARMED/AIRBORNE. :class:`TelemetryPump` drains the telemetry ring either from a writer
thread (real time) or after every cycle (simulated clock: deterministic runs).

This module knows the cycle only through :class:`LoopCycle` (what a scheduler reads and calls),
so ``firmware.py`` can keep ``Firmware.run`` as a thin delegate without an import cycle.
"""

from __future__ import annotations

import contextlib
import gc
import threading
from collections.abc import Callable
from typing import Protocol

from drivers.imu import ImuSample, ImuSource
from drivers.timebase import NEVER_NS
from firmware_py.clock import Clock
from firmware_py.config import LoopConfig
from firmware_py.state_machine import State
from firmware_py.stats import LoopStats
from firmware_py.telemetry import Recorder, TelemetryRing, TelemetryWriter

# IMU-triggered loop: with no new attitude sample 1.5 periods after the last step, the watchdog steps.
IMU_WATCHDOG_PERIODS_NUM, IMU_WATCHDOG_PERIODS_DEN = 3, 2


class LoopCycle(Protocol):
    """What the schedulers need from the cycle (:class:`~firmware_py.firmware.Firmware` is one)."""

    clock: Clock
    imu: ImuSource
    sample: ImuSample
    stats: LoopStats
    period_ns: int
    imu_age_ns: int

    def step(self) -> State:
        """One control cycle at ``clock.now_ns()``; never raises."""
        ...

    def count_deadline(self, missed: int, t1_ns: int) -> None:
        """A step that ended at ``t1_ns`` missed ``missed`` deadlines (0: on time)."""
        ...


# ------------------------------------------------------------------ policies ---
class GcPolicy:
    """The cyclic garbage collector around a flight (``enabled``: ``agro run`` sets it).

    :meth:`start` collects and ``gc.freeze()``s the start-up objects (before the drivers'
    start-up clocks begin: a full collection takes tens of ms, enough to eat the start-up
    heartbeat window); :meth:`on_state` disables the collector while ARMED/AIRBORNE (a collection
    walks every tracked object: milliseconds at this heap size, i.e. a missed deadline in flight;
    the step creates no cyclic garbage, so nothing accumulates from it) and re-enables it in
    IDLE/LANDED/FAULT; :meth:`stop` re-enables and unfreezes at shutdown.
    """

    __slots__ = ("enabled",)

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled

    def start(self) -> None:
        if self.enabled:
            gc.collect()
            gc.freeze()

    def on_state(self, state: State) -> None:
        if self.enabled:
            if state is State.ARMED or state is State.AIRBORNE:
                gc.disable()
            else:
                gc.enable()

    def stop(self) -> None:
        if self.enabled:
            gc.enable()
            gc.unfreeze()


class TelemetryPump:
    """Moves committed telemetry records from the ring into the recorder.

    ``threaded``: a :class:`~firmware_py.telemetry.TelemetryWriter` thread drains the ring (only
    when there is a recorder); otherwise :meth:`after_cycle` drains it synchronously at the end
    of every cycle, which keeps lockstep runs deterministic. ``threaded=None``: a thread unless
    the clock is simulated.
    """

    __slots__ = ("recorder", "ring", "writer")

    def __init__(self, ring: TelemetryRing, recorder: Recorder | None, threaded: bool) -> None:
        self.ring = ring
        self.recorder = recorder
        self.writer: TelemetryWriter | None = (
            TelemetryWriter(ring, recorder) if (threaded and recorder is not None) else None)

    def start(self) -> None:
        if self.writer is not None:
            self.writer.start()

    def after_cycle(self) -> None:
        """End of a cycle: drain now unless the writer thread does it."""
        if self.writer is None:
            self.ring.drain(self.recorder)

    def stop(self) -> None:
        """Stop the writer, drain what is left and close the recorder. Never raises."""
        if self.writer is not None:
            with contextlib.suppress(Exception):
                self.writer.stop()
        if self.recorder is not None:
            with contextlib.suppress(Exception):
                self.ring.drain(self.recorder)
            with contextlib.suppress(Exception):
                self.recorder.close()


# ---------------------------------------------------------------- schedulers ---
class GridLoop:
    """Cycles on absolute deadlines start + k·period (module docstring)."""

    def __init__(self, fw: LoopCycle) -> None:
        self.fw = fw
        self.grid_start_ns: int | None = None   # t of deadline 0 (first run); later runs continue it
        self.grid_k = 0                         # index of the next deadline

    def run(self, max_cycles: int | None = None, stop: threading.Event | None = None) -> LoopStats:
        """Run cycles until ``max_cycles`` or ``stop``; returns the loop statistics.

        ``start`` is the clock at the first call; a later call continues the same grid (its first
        step is one period after the previous run's last step; a pause between runs is realigned
        to the grid, not counted as overruns)."""
        fw = self.fw
        clock = fw.clock
        period = fw.period_ns
        stats = fw.stats
        step = fw.step
        count = fw.count_deadline
        now = clock.now_ns()
        if self.grid_start_ns is None:
            start = self.grid_start_ns = now
            k = 0
        else:
            start = self.grid_start_ns
            k = self.grid_k
            if start + k * period < now:
                k = (now - start + period - 1) // period
        n = 0
        while max_cycles is None or n < max_cycles:
            if stop is not None and stop.is_set():
                break
            deadline = start + k * period
            clock.sleep_until(deadline)
            t0 = clock.now_ns()
            step()
            t1 = clock.now_ns()
            n += 1
            k += 1
            nxt = start + k * period
            missed = (t1 - nxt - 1) // period + 1 if t1 > nxt else 0   # grid points in [nxt, t1)
            k += missed
            count(missed, t1)
            stats.record(t0 - deadline, t1 - t0, fw.imu_age_ns)
            self.grid_k = k
        return stats


class ImuTriggeredLoop:
    """Step as soon as a new IMU attitude sample has arrived; the fixed rate is the watchdog.

    docs/design.md §7 (IMU latency): with a free-running grid a sample waits up to a whole period for the
    next deadline; here it waits only for its own detection. Between steps the loop polls
    the IMU (:meth:`_wait_for_sample`: ``imu.poll`` into the same sample the step reads)
    until ``sample.updates`` moves, or until the watchdog deadline — the previous step's
    start + 1.5 periods — when it steps anyway (stale or lost stream: the step's own checks
    fault on age). The first step runs at once. A step that ends after its start + one
    period is an overrun (counted like the grid loop's, same burst fault). The stats'
    period error is the dispatch delay: step start − sample detection (triggered) or − the
    watchdog deadline. ``run(n); run(m)`` continues the same watchdog chain.
    """

    def __init__(self, fw: LoopCycle, loop_cfg: LoopConfig) -> None:
        self.fw = fw
        self.poll_ns = loop_cfg.imu_trigger_poll_us * 1000
        self.watchdog_ns = fw.period_ns * IMU_WATCHDOG_PERIODS_NUM // IMU_WATCHDOG_PERIODS_DEN
        self.spin_ns = loop_cfg.spin_us * 1000   # real time: spin-poll this close to the expected sample
        self.watchdog_steps = 0         # steps the watchdog started (no new sample)
        self._trigger_updates = -1      # sample.updates after the previous triggered step
        self._watchdog_at_ns: int | None = None
        self._expect_ns = -NEVER_NS     # when the next sample is expected (last detection + period)

    def run(self, max_cycles: int | None = None, stop: threading.Event | None = None) -> LoopStats:
        fw = self.fw
        clock = fw.clock
        period = fw.period_ns
        stats = fw.stats
        s = fw.sample
        # A real-time source that can block until input arrives (MavlinkImu.wait_input); under a
        # simulated clock time only moves through sleep_until, so poll every poll_ns there.
        imu = fw.imu
        wait = imu.wait_input if imu.waits_for_input and not clock.simulated else None
        watchdog = self._watchdog_at_ns
        if watchdog is None:
            watchdog = clock.now_ns()
            self._trigger_updates = s.updates
        n = 0
        while max_cycles is None or n < max_cycles:
            if stop is not None and stop.is_set():
                break
            detected = self._wait_for_sample(watchdog, wait)
            t0 = clock.now_ns()
            fw.step()
            t1 = clock.now_ns()
            self._trigger_updates = s.updates
            n += 1
            if detected < 0:
                self.watchdog_steps += 1
                ref = watchdog
            else:
                ref = detected
            nxt = t0 + period
            fw.count_deadline((t1 - nxt - 1) // period + 1 if t1 > nxt else 0, t1)
            stats.record(t0 - ref, t1 - t0, fw.imu_age_ns)
            watchdog = t0 + self.watchdog_ns
            self._watchdog_at_ns = watchdog
        return stats

    def _wait_for_sample(self, watchdog_ns: int, wait: Callable[[int], object] | None) -> int:
        """Poll the IMU until a new attitude sample is in (→ the time it was seen) or the
        watchdog deadline has come (→ −1). Polls at once, so a sample that arrived during the
        previous step is taken without waiting. An exception from the IMU ends the wait (the
        step then meets it again and faults).

        Real time (``wait(timeout_ns)`` blocks until the link may be readable, e.g. select(2)):
        like the grid loop's clock_nanosleep + spin, it blocks until ``loop.spin_us`` before the
        expected sample (previous detection + one period), then spin-polls until
        ``spin_us`` after it, and blocks again (until the watchdog) if the sample is later —
        a waking thread costs tens of µs here, a poll about one. Without ``wait`` (simulated
        clock) the clock jumps to its ``next_event()`` (the simulated IMU's next visible frame)
        when it has one, else sleeps ``imu_trigger_poll_us`` between polls; never past the
        watchdog deadline."""
        fw = self.fw
        clock = fw.clock
        imu = fw.imu
        s = fw.sample
        seen = self._trigger_updates
        poll_ns = self.poll_ns
        spin_from = self._expect_ns - self.spin_ns
        spin_to = self._expect_ns + self.spin_ns
        while True:
            now = clock.now_ns()
            try:
                imu.poll(now, s)
            except Exception:
                return now
            if s.updates != seen:
                self._expect_ns = now + fw.period_ns
                return now
            if now >= watchdog_ns:
                return -1
            if wait is not None:
                if now < spin_from:
                    wait((spin_from if spin_from < watchdog_ns else watchdog_ns) - now)
                elif now >= spin_to:
                    wait(watchdog_ns - now)
                # else: inside the spin window, poll again at once
            else:
                nxt = clock.next_event()
                if nxt <= now:
                    nxt = now + poll_ns
                clock.sleep_until(nxt if nxt < watchdog_ns else watchdog_ns)


__all__ = ["IMU_WATCHDOG_PERIODS_DEN", "IMU_WATCHDOG_PERIODS_NUM", "GcPolicy", "GridLoop",
           "ImuTriggeredLoop", "LoopCycle", "TelemetryPump"]
