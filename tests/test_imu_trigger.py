"""IMU-triggered loop (``[loop] imu_trigger``, docs/design.md §7) under simulated time.

The step must run at the simulated instant a new attitude sample is seen (the first poll at
or after its arrival), the watchdog must step 1.5 periods after the previous step when no
sample comes, and with the option off the loop stays on its k·period grid. Expected step
times are computed independently from the arrival schedule. No timing assertions.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import replace

import pytest

from drivers.imu import ImuSample, ImuSource, ImuStats
from firmware_py.clock import Clock, SimClock
from firmware_py.config import Config, parse_config
from firmware_py.errors import ConfigError
from firmware_py.state_machine import State
from tests.test_firmware_fakes import make_rig

G = 9.80665
MS = 1_000_000


class ScheduledImu(ImuSource):
    """Attitude samples that 'arrive' at given times: poll(now) takes every one due by now."""

    def __init__(self, arrivals_ns: Sequence[int]) -> None:
        self.stats = ImuStats()
        self.arrivals = sorted(arrivals_ns)
        self.next = 0
        self.polls: list[int] = []

    def open(self) -> None:
        return None

    def poll(self, now_ns: int, sample: ImuSample) -> int:
        self.polls.append(now_ns)
        got = 0
        while self.next < len(self.arrivals) and self.arrivals[self.next] <= now_ns:
            self.next += 1
            got += 1
        if got:
            sample.attitude_rad[:] = [math.radians(-10.0), math.radians(5.0), 0.0]
            sample.rates_rad_s[:] = [0.0, 0.0, 0.0]
            sample.accel_m_s2[:] = [0.0, 0.0, G]
            sample.attitude_rx_ns = now_ns
            sample.accel_rx_ns = now_ns
            sample.updates += got
            self.stats.received += got
        return got

    def fault_reason(self) -> str:
        return ""

    def close(self) -> None:
        return None


def trig_cfg(cfg: Config, on: bool = True, poll_us: int = 50) -> Config:
    return replace(cfg, loop=replace(cfg.loop, imu_trigger=on, imu_trigger_poll_us=poll_us))


def expected_steps(arrivals: Sequence[int], n: int, t_start: int, poll_ns: int,
                   watchdog_ns: int) -> list[int]:
    """Independent model: step 0 at t_start; then poll at t_prev, t_prev + poll, ... and step at the
    first poll that finds an arrival later than the previous step's poll, or at t_prev + watchdog."""
    steps = [t_start]
    taken = sum(1 for a in arrivals if a <= t_start)
    while len(steps) < n:
        t_prev = steps[-1]
        wd = t_prev + watchdog_ns
        t = t_prev
        while True:
            if sum(1 for a in arrivals if a <= t) > taken:
                break
            if t >= wd:
                break
            t = min(t + poll_ns, wd)
        taken = sum(1 for a in arrivals if a <= t)
        steps.append(t)
    return steps


def rig(cfg: Config, arrivals: Sequence[int], **kw: object):  # type: ignore[no-untyped-def]
    fw, _fake, hubs, steer, clock = make_rig(cfg, **kw)
    imu = ScheduledImu(arrivals)
    fw.imu = imu
    return fw, imu, hubs, steer, clock


def step_times(drv) -> list[int]:  # type: ignore[no-untyped-def]
    return [t for t, _ in drv.sent if t >= 0]


def test_step_runs_at_the_instant_a_sample_arrives(cfg: Config) -> None:
    c = trig_cfg(cfg, poll_us=50)
    arrivals = [300_000, 1_250_000, 2_200_000, 2_350_000, 3_100_000]   # on the 50 µs poll grid
    fw, _imu, hubs, steer, clock = rig(c, arrivals)
    fw.run(max_cycles=6)
    got = step_times(hubs)
    assert got == [0, *arrivals]
    assert step_times(steer) == got
    assert fw.watchdog_steps == 1          # step 0 runs at once, before any sample
    assert clock.now_ns() == arrivals[-1]


def test_off_grid_arrival_steps_at_the_first_poll_after_it(cfg: Config) -> None:
    c = trig_cfg(cfg, poll_us=40)
    arrivals = [310_000, 1_005_000, 1_999_999]
    fw, _imu, hubs, _steer, _clock = rig(c, arrivals)
    fw.run(max_cycles=4)
    exp = expected_steps(arrivals, 4, 0, 40_000, fw.imu_watchdog_ns)
    assert step_times(hubs) == exp
    # hand check of the first: polls at 0, 40, ..., 320 µs → first at/after 310 µs is 320 µs
    assert exp[1] == 320_000


def test_watchdog_steps_at_one_and_a_half_periods_without_samples(cfg: Config) -> None:
    c = trig_cfg(cfg, poll_us=50)
    fw, imu, hubs, _steer, _clock = rig(c, [])
    fw.run(max_cycles=5)
    wd = fw.imu_watchdog_ns
    assert wd == 3 * fw.period_ns // 2
    assert step_times(hubs) == [k * wd for k in range(5)]
    assert fw.watchdog_steps == 5
    # each wait between steps polled at 0, 50, ..., 1500 µs (31 polls); + the first wait's one
    # poll at t = 0 and the 5 steps' own polls
    assert len(imu.polls) == 4 * (wd // 50_000 + 1) + 1 + 5
    assert imu.polls[:5] == [0, 0, 0, 50_000, 100_000]


def test_samples_then_silence_then_samples(cfg: Config) -> None:
    c = trig_cfg(cfg, poll_us=50)
    arrivals = [1_000_000, 2_000_000, 6_000_000, 7_000_000]
    fw, _imu, hubs, _steer, _clock = rig(c, arrivals)
    fw.run(max_cycles=8)
    exp = expected_steps(arrivals, 8, 0, 50_000, fw.imu_watchdog_ns)
    assert step_times(hubs) == exp
    assert exp == [0, 1_000_000, 2_000_000, 3_500_000, 5_000_000, 6_000_000, 7_000_000, 8_500_000]
    assert fw.watchdog_steps == 4          # t = 0, 3.5, 5.0, 8.5 ms


def test_sample_arriving_during_a_step_is_taken_right_after_it(cfg: Config) -> None:
    c = trig_cfg(cfg, poll_us=50)
    arrivals = [1_000_000, 1_100_000]     # the second lands while step 1 computes
    fw, _imu, hubs, _steer, clock = rig(c, arrivals)

    def burn(now_ns: int) -> None:
        if now_ns == 1_000_000:
            clock.advance(200_000)        # step 1 takes 200 µs of simulated time
    hubs.on_send = burn
    fw.run(max_cycles=3)
    # step 1's own poll (at 1.0 ms, before the burn) did not see the 1.1 ms sample; the wait's
    # first poll after the step (1.2 ms) does, without waiting
    assert step_times(hubs) == [0, 1_000_000, 1_200_000]
    assert fw.stats.overruns == 0


def test_consecutive_triggered_runs_continue_the_watchdog_chain(cfg: Config) -> None:
    c = trig_cfg(cfg, poll_us=50)
    arrivals = [700_000, 1_400_000]
    a = rig(c, arrivals)
    a[0].run(max_cycles=5)
    b = rig(c, arrivals)
    b[0].run(max_cycles=2)
    b[0].run(max_cycles=3)
    exp = expected_steps(arrivals, 5, 0, 50_000, a[0].imu_watchdog_ns)
    assert step_times(b[2]) == step_times(a[2]) == exp


def test_option_off_keeps_the_period_grid(cfg: Config) -> None:
    c = trig_cfg(cfg, on=False)
    arrivals = [300_000, 1_250_000, 2_200_000]
    intervals: list[tuple[int, int]] = []
    fw, _imu, hubs, _steer, _clock = rig(c, arrivals)
    fw.clock = SimClock(0, lambda t0, t1: intervals.append((t0, t1)))
    fw.run(max_cycles=4)
    assert step_times(hubs) == [k * fw.period_ns for k in range(4)]
    assert intervals == [(k * fw.period_ns, (k + 1) * fw.period_ns) for k in range(3)]
    assert fw.watchdog_steps == 0


def test_triggered_loop_flies_airborne_and_faults_stale_on_silence(cfg: Config) -> None:
    """Free fall via a fresh 1 kHz stream → AIRBORNE with torque; the stream stops → watchdog
    steps see the sample age grow → FAULT (imu stale) with zero torque."""
    c = trig_cfg(cfg, poll_us=50)
    arrivals = [k * MS + 250_000 for k in range(200)]   # phase 0.25 ms off the loop start
    fw, imu, hubs, _steer, _clock = rig(c, arrivals)
    orig = imu.poll

    def poll(now_ns: int, sample: ImuSample) -> int:
        n = orig(now_ns, sample)
        if n:
            sample.accel_m_s2[:] = [0.0, 0.0, 0.0]     # free fall
        return n
    imu.poll = poll  # type: ignore[method-assign]
    fw.arm()
    fw.run(max_cycles=150)
    assert fw.state is State.AIRBORNE
    assert step_times(hubs)[1:150] == arrivals[:149]
    assert any(v != 0.0 for v in hubs.sent[-1][1])
    fw.run(max_cycles=200)          # arrivals run out after 199.25 ms
    assert fw.state is State.FAULT and "stale" in fw.sm.fault_reason
    assert hubs.sent[-1][1] == (0.0,) * 4
    assert fw.watchdog_steps > 0


class ManualClock(Clock):
    """A clock that is not ``simulated`` (looks like a real-time clock to the loop), moved by the fake IMU."""

    def __init__(self) -> None:
        self.t = 0

    def now_ns(self) -> int:
        return self.t

    def sleep_until(self, deadline_ns: int) -> None:
        self.t = max(self.t, deadline_ns)


class BlockingImu(ScheduledImu):
    """Offers ``wait_input(timeout_ns)`` like MavlinkImu: 'blocks' until the next arrival or the timeout."""

    waits_for_input = True

    def __init__(self, arrivals_ns: Sequence[int], clock: ManualClock) -> None:
        super().__init__(arrivals_ns)
        self.clock = clock
        self.waits: list[tuple[int, int]] = []

    def wait_input(self, timeout_ns: int) -> bool:
        now = self.clock.t
        self.waits.append((now, timeout_ns))
        nxt = self.arrivals[self.next] if self.next < len(self.arrivals) else None
        if nxt is not None and nxt <= now + timeout_ns:
            self.clock.t = max(now, nxt)
            return True
        self.clock.t = now + timeout_ns
        return False


def test_real_time_clock_blocks_in_the_imu_wait_instead_of_polling(cfg: Config) -> None:
    """spin_us = 0: block until the expected sample (previous one + a period), then until the watchdog."""
    c = replace(trig_cfg(cfg, poll_us=50), loop=replace(trig_cfg(cfg).loop, spin_us=0))
    fw, _fake, hubs, _steer, _clock = make_rig(c, telemetry_thread=False)
    clock = ManualClock()
    imu = BlockingImu([123_456, 1_000_001, 5_000_000], clock)
    fw.imu = imu
    fw.clock = clock
    fw.run(max_cycles=5)
    wd, period = fw.imu_watchdog_ns, fw.period_ns
    assert step_times(hubs) == [0, 123_456, 1_000_001, 1_000_001 + wd, 1_000_001 + 2 * wd]
    assert imu.waits == [
        (0, wd),                                         # nothing expected yet: up to the watchdog
        (123_456, period),                               # up to the expected next sample ...
        (1_000_001, period),
        (2_000_001, 1_000_001 + wd - 2_000_001),         # ... which is late: on to the watchdog
        (1_000_001 + wd, wd),                            # no expectation after a watchdog step
    ]
    assert fw.watchdog_steps == 3


class CostlyPollImu(BlockingImu):
    """Each poll takes 1 µs of the (manual) clock, as a real poll takes real time."""

    def poll(self, now_ns: int, sample: ImuSample) -> int:
        n = super().poll(now_ns, sample)
        self.clock.t += 1_000
        return n


def test_real_time_wait_spins_only_around_the_expected_sample(cfg: Config) -> None:
    c = replace(trig_cfg(cfg), loop=replace(trig_cfg(cfg).loop, spin_us=200))
    fw, _fake, hubs, _steer, _clock = make_rig(c, telemetry_thread=False)
    clock = ManualClock()
    # sample 2 is 50 µs late (inside the ±200 µs spin window), sample 3 is 400 µs late (outside)
    arrivals = [100_000, 1_150_000, 2_550_000]
    imu = CostlyPollImu(arrivals, clock)
    fw.imu = imu
    fw.clock = clock
    fw.run(max_cycles=4)
    steps = step_times(hubs)
    period, spin = fw.period_ns, 200_000
    assert len(steps) == 4 and fw.watchdog_steps == 1          # only step 0 (nothing yet)
    for a, t in zip(arrivals, steps[1:], strict=True):
        assert 0 <= t - a <= 2_000          # found within a poll or two of its arrival
    # each wait is asked for at the clock reading of the poll before it (which then took 1 µs)
    d1 = steps[1] - 1_000                   # detection = that poll's clock reading
    # after step 1: one wait, exactly up to spin_us before the expected sample, then spinning
    waits_after_1 = [(t - 1_000, to) for t, to in imu.waits if steps[1] <= t < steps[2]]
    assert len(waits_after_1) == 1 and sum(waits_after_1[0]) == d1 + period - spin
    # sample 3: a wait up to the spin window, spinning through it, then a wait up to the watchdog
    d2 = steps[2] - 1_000
    waits_after_2 = [(t - 1_000, to) for t, to in imu.waits if steps[2] <= t < steps[3]]
    assert len(waits_after_2) == 2
    assert sum(waits_after_2[0]) == d2 + period - spin
    assert waits_after_2[1][0] >= d2 + period + spin
    assert sum(waits_after_2[1]) == steps[2] + fw.imu_watchdog_ns
    polls_in_window = [t for t in imu.polls if d2 + period - spin <= t < d2 + period + spin]
    assert len(polls_in_window) > 300      # it spun (1 µs a poll) through the ±200 µs window


def test_config_key_parses_and_rejects_garbage(raw_cfg: dict) -> None:  # type: ignore[type-arg]
    # the shipped config is locked to the IMU; a config without the key keeps the fixed grid
    assert parse_config(raw_cfg).loop.imu_trigger is True
    del raw_cfg["loop"]["imu_trigger"]
    assert parse_config(raw_cfg).loop.imu_trigger is False
    raw_cfg["loop"]["imu_trigger"] = True
    raw_cfg["loop"]["imu_trigger_poll_us"] = 25
    c = parse_config(raw_cfg)
    assert c.loop.imu_trigger is True and c.loop.imu_trigger_poll_us == 25
    raw_cfg["loop"]["imu_trigger"] = "yes"
    with pytest.raises(ConfigError, match="imu_trigger"):
        parse_config(raw_cfg)
    raw_cfg["loop"]["imu_trigger"] = True
    raw_cfg["loop"]["imu_trigger_poll_us"] = 0
    with pytest.raises(ConfigError, match="imu_trigger_poll_us"):
        parse_config(raw_cfg)


# ---- lockstep: the simulated clock jumps to the next IMU frame, the shipped loop is locked ----------

def test_sim_clock_jumps_to_the_next_event_instead_of_polling(cfg: Config) -> None:
    c = trig_cfg(cfg, poll_us=20)
    arrivals = [333_333, 1_333_333, 2_333_334, 3_333_335]     # off any poll grid
    fw, imu, hubs, _steer, clock = rig(c, arrivals)
    clock.next_event = lambda: next((a for a in arrivals if a > clock.now_ns()), 1 << 62)
    fw.run(max_cycles=5)
    assert step_times(hubs) == [0, *arrivals]                  # exactly at each arrival
    # a step's own poll plus one poll after each jump; a 20 µs poll grid would need ~250 polls
    assert len(imu.polls) <= 3 * len(arrivals) + 2


def test_lockstep_with_a_drifting_autopilot_uses_every_sample_once(cfg: Config) -> None:
    """50 ppm fast autopilot clock, the IMU-locked loop: each step sees exactly one new
    attitude sample (none doubled, none skipped), at the sample's arrival; and the run repeats exactly."""
    from drivers.mavlink_imu import MavlinkImu
    from drivers.mavlink_link import MemoryLink
    from hil.robot.imu_sim import ImuSimConfig, ImuSimulator

    def run() -> tuple[list[int], list[int]]:
        link = MemoryLink()
        sim = ImuSimulator(link.sim_end(), ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0,
                                                        clock_drift_ppm=50.0, latency_s=0.0003))
        fw, _fake, hubs, _steer, clock = make_rig(trig_cfg(cfg))
        imu = MavlinkImu(cfg.imu, link.firmware_end())
        fw.imu = imu
        clock.on_advance = lambda t0, t1: sim.tick(t1, (0.1, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, -G))
        clock.next_event = sim.next_visible_ns
        updates = []
        for _ in range(400):
            fw.run(max_cycles=1)
            updates.append(fw.sample.updates)
        return step_times(hubs), updates

    steps, updates = run()
    assert (steps, updates) == run()
    used = [b - a for a, b in itertools.pairwise(updates[50:])]
    assert used == [1] * len(used)
    # the autopilot's period on our clock: 1 ms / (1 + 50e-6) → 999 950 ns between steps
    gaps = {b - a for a, b in itertools.pairwise(steps[50:])}
    assert gaps <= {999_950, 999_949, 999_951}
