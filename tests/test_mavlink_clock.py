"""drivers.mavlink_clock.AutopilotClock on its own, against the physics of the link.

An autopilot whose clock reads local − D, frames delayed by d ≥ 0 on the way to us (up) and
back: the TIMESYNC estimate is D + (d_down − d_up)/2 (exactly D on a symmetric link), the
min-filter's age of a sample is its extra delay over the fastest delivery (within the leak), and
no mapped time is ever later than its receive time.
"""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.mavlink_clock import (
    OFFSET_LEAK_PPM,
    OFFSET_RESET_NS,
    TIMESYNC_MAX_RTT_NS,
    TIMESYNC_MAX_UNANSWERED,
    TIMESYNC_PERIOD_NS,
    TIMESYNC_RTT_SLACK_NS,
    AutopilotClock,
)

MS = 1_000_000
T0_NS = 5_000_000_000_000           # local clock at the start (ns); the autopilot's reads T0 − D


def _exchange(clock: AutopilotClock, t_ns: int, d_ns: int, up_ns: int, down_ns: int) -> bool:
    """One TIMESYNC request at local ``t_ns`` answered by an autopilot whose clock is local − d_ns."""
    ts1 = clock.timesync_request(t_ns)
    tc1 = ts1 + up_ns - d_ns        # the autopilot's clock when the request arrives
    return clock.on_timesync(ts1 + up_ns + down_ns, tc1, ts1)


@settings(max_examples=200, deadline=None)
@given(d_ns=st.integers(-10**15, 10**15).filter(lambda d: T0_NS - d > 0),
       up_ns=st.integers(0, TIMESYNC_MAX_RTT_NS // 2), down_ns=st.integers(0, TIMESYNC_MAX_RTT_NS // 2),
       boot_ms=st.integers(0, 10**6))
def test_timesync_offset_is_the_clock_difference_plus_half_the_asymmetry(d_ns: int, up_ns: int, down_ns: int,
                                                                        boot_ms: int) -> None:
    clock = AutopilotClock()
    assert clock.clock_source == "min-filter"
    assert _exchange(clock, T0_NS, d_ns, up_ns, down_ns)
    assert clock.clock_source == "timesync" and clock.timesync_tries == 0
    assert abs(clock.timesync_offset_ns - (d_ns + (down_ns - up_ns) / 2)) <= 0.5
    # a sample stamped boot_ms by the autopilot, received "now": local time boot_ms + offset, ≤ now
    now = T0_NS + 10**9
    mapped = clock.map_time(now, boot_ms)
    assert mapped == min(boot_ms * MS + clock.timesync_offset_ns, now)


def test_symmetric_link_gives_the_exact_offset_and_a_constant_latency_is_seen() -> None:
    clock = AutopilotClock()
    d, latency = 123_456_789, 2 * MS
    assert _exchange(clock, T0_NS, d, latency, latency)
    assert clock.timesync_offset_ns == d
    t_ap_ms = (T0_NS - d) // MS + 10                 # a sample taken at autopilot time t_ap_ms
    rx = t_ap_ms * MS + d + latency                  # delivered `latency` later
    assert rx - clock.map_time(rx, t_ap_ms) == latency


def test_slow_replies_stale_answers_and_autopilot_requests_are_not_used() -> None:
    clock = AutopilotClock()
    assert _exchange(clock, T0_NS, 0, 1 * MS, 1 * MS)          # best round trip: 2 ms
    best_offset = clock.timesync_offset_ns
    slow = 2 * 2 * MS + TIMESYNC_RTT_SLACK_NS + 2             # just over 2·best + slack
    assert not _exchange(clock, T0_NS + 10**9, 7 * MS, slow // 2, slow - slow // 2)
    assert clock.timesync_offset_ns == best_offset and clock.timesync_tries == 0   # answered, not used
    assert not _exchange(clock, T0_NS + 2 * 10**9, 0, TIMESYNC_MAX_RTT_NS, 1)      # over the RTT limit
    assert clock.timesync_tries == 1                          # not an answer that counts
    ts1 = clock.timesync_request(T0_NS + 3 * 10**9)
    assert not clock.on_timesync(ts1 + MS, 0, ts1)            # tc1 = 0: the autopilot's own request
    assert not clock.on_timesync(ts1 + MS, 5, ts1 - 1)        # an answer to another node's request
    assert clock.on_timesync(ts1 + 2 * MS, ts1 + MS, ts1)     # the real answer still counts
    assert not clock.on_timesync(ts1 + 2 * MS, ts1 + MS, ts1)  # but only once


def test_requests_are_scheduled_a_period_apart_and_counted_until_answered() -> None:
    clock = AutopilotClock()
    assert clock.next_timesync_ns == 0
    for k in range(TIMESYNC_MAX_UNANSWERED):
        assert clock.timesync_request(T0_NS + k * TIMESYNC_PERIOD_NS) == T0_NS + k * TIMESYNC_PERIOD_NS
        assert clock.next_timesync_ns == T0_NS + (k + 1) * TIMESYNC_PERIOD_NS
    assert clock.timesync_tries == TIMESYNC_MAX_UNANSWERED
    assert AutopilotClock(timesync=False).timesync_tries == TIMESYNC_MAX_UNANSWERED   # never asks


@settings(max_examples=200, deadline=None)
@given(c_ns=st.integers(0, 10**12), period_ms=st.integers(1, 50),
       jitter=st.lists(st.integers(0, 20 * MS), min_size=1, max_size=200))
def test_min_filter_age_is_the_delay_over_the_fastest_delivery(c_ns: int, period_ms: int,
                                                               jitter: list[int]) -> None:
    """Samples every period_ms, delivered c + j_k after they were taken (j_0 = 0: the fastest):
    the age rx − mapped is j_k, less at most the leak since the first sample, and never negative."""
    clock = AutopilotClock(timesync=False)
    jitter[0] = 0
    for k, j in enumerate(jitter):
        boot_ms = 1000 + k * period_ms
        rx = boot_ms * MS + c_ns + j
        age = rx - clock.map_time(rx, boot_ms)
        leak = (k * period_ms * MS + j) * OFFSET_LEAK_PPM // 1_000_000 + 1
        assert 0 <= age <= j
        assert age >= j - leak
    assert clock.clock_source == "min-filter"


def test_min_filter_restarts_after_a_reboot_of_the_autopilot() -> None:
    clock = AutopilotClock(timesync=False)
    rx = T0_NS
    assert clock.map_time(rx, 600_000) == rx                 # first sample: age 0 by definition
    rx += 5 * MS
    leak = 5 * MS * OFFSET_LEAK_PPM // 1_000_000               # the estimate's upward leak over 5 ms
    assert rx - clock.map_time(rx, 600_001) == 4 * MS - leak   # 1 ms later, delivered 4 ms slower
    rx += 5 * MS                                              # rebooted: time_boot_ms starts again
    assert (rx - 20 * MS) - (T0_NS - 600_000 * MS) > OFFSET_RESET_NS
    assert clock.map_time(rx, 20) == rx                       # a new estimate, not a 10-minute age
