"""The autopilot's clock on ours: the local time of a MAVLink sample stamped ``time_boot_ms``.

t_local = time_boot_ms·10⁶ + ô, never later than the receive time. Two estimates of the offset ô
(local − autopilot time, ns):

* TIMESYNC, when the autopilot answers it: a request once a second (tc1 = 0, ts1 = our time); the
  reply's tc1 is the autopilot's ns since boot, so with a symmetric link ô = (ts1 + t_rx)/2 − tc1.
  A reply is used when its round trip is within 2·best + ``TIMESYNC_RTT_SLACK_NS`` (a slow reply
  says little) and at most ``TIMESYNC_MAX_RTT_NS``: a constant latency is then seen.
* Else (``TIMESYNC_MAX_UNANSWERED`` requests unanswered, or TIMESYNC off) the running minimum of
  (receive time − autopilot time), leaking upwards by ``OFFSET_LEAK_PPM`` of the elapsed time (clock
  drift) and reset when the offset jumps by more than ``OFFSET_RESET_NS`` (a reboot): the age
  relative to the fastest delivery seen.

:class:`AutopilotClock` is pure state and arithmetic; :class:`drivers.mavlink_imu.MavlinkImu`
sends the requests it schedules and feeds it the replies.
"""

from __future__ import annotations

OFFSET_LEAK_PPM = 200           # time-offset estimate: upward leak per elapsed time (> clock drift)
OFFSET_RESET_NS = 1_000_000_000  # offset jump above this → new estimate (autopilot rebooted)
TIMESYNC_PERIOD_NS = 1_000_000_000   # one TIMESYNC request a second
TIMESYNC_MAX_UNANSWERED = 5          # then the autopilot does not answer: time_boot_ms min-filter only
TIMESYNC_MAX_RTT_NS = 250_000_000    # a longer round trip says nothing about the offset
TIMESYNC_RTT_SLACK_NS = 1_000_000    # a reply is used when its RTT is within 2·best + this


class AutopilotClock:
    """time_boot_ms → local clock through TIMESYNC or the min-filter (see the module docstring)."""

    __slots__ = ("_offset_at_ns", "_offset_ns", "_ts_best_rtt_ns", "_ts_sent_ns", "next_timesync_ns",
                 "timesync_offset_ns", "timesync_rtt_ns", "timesync_tries")

    def __init__(self, timesync: bool = True) -> None:
        self.next_timesync_ns = 0             # when the next TIMESYNC request is due
        self.timesync_tries = 0 if timesync else TIMESYNC_MAX_UNANSWERED   # unanswered requests
        self._ts_sent_ns = -1                 # ts1 of the last request
        self.timesync_offset_ns = 0           # local − autopilot time (ns), valid when timesync_rtt_ns ≥ 0
        self.timesync_rtt_ns = -1
        self._ts_best_rtt_ns = -1
        self._offset_ns = 0                   # the min-filter's estimate
        self._offset_at_ns = -1               # −1: no estimate yet

    def map_time(self, now_ns: int, boot_ms: int) -> int:
        """Local-clock time of an autopilot sample stamped ``boot_ms``, received at ``now_ns``: through
        the TIMESYNC offset when the autopilot answers it, else the running min-filter of
        (receive − autopilot time); never later than ``now_ns``. The min-filter is updated either way."""
        t = boot_ms * 1_000_000
        off = now_ns - t
        at = self._offset_at_ns
        if at < 0:
            est = off
        else:
            est = self._offset_ns + (now_ns - at) * OFFSET_LEAK_PPM // 1_000_000
            if off < est or off - est > OFFSET_RESET_NS:
                est = off
        self._offset_ns = est
        self._offset_at_ns = now_ns
        if self.timesync_rtt_ns >= 0:
            est = self.timesync_offset_ns
        mapped = t + est
        return mapped if mapped < now_ns else now_ns

    @property
    def clock_source(self) -> str:
        """'timesync' when the TIMESYNC offset maps the autopilot's clock, else 'min-filter'."""
        return "timesync" if self.timesync_rtt_ns >= 0 else "min-filter"

    def timesync_request(self, now_ns: int) -> int:
        """Note a TIMESYNC request sent now (the next is due a period later); its ts1 (= ``now_ns``)."""
        self.next_timesync_ns = now_ns + TIMESYNC_PERIOD_NS
        self.timesync_tries += 1
        self._ts_sent_ns = now_ns
        return now_ns

    def on_timesync(self, now_ns: int, tc1: int, ts1: int) -> bool:
        """A TIMESYNC received at ``now_ns``; True when it answered our last request and its round
        trip was short enough to set the offset (a request from the autopilot, tc1 = 0, or an
        answer to another node's request is ignored)."""
        if tc1 == 0 or ts1 != self._ts_sent_ns or self._ts_sent_ns < 0:
            return False
        self._ts_sent_ns = -1
        rtt = now_ns - ts1
        if rtt < 0 or rtt > TIMESYNC_MAX_RTT_NS:
            return False
        self.timesync_tries = 0
        best = self._ts_best_rtt_ns
        if best < 0 or rtt < best:
            self._ts_best_rtt_ns = best = rtt
        if rtt <= 2 * best + TIMESYNC_RTT_SLACK_NS:
            self.timesync_offset_ns = (ts1 + now_ns) // 2 - tc1
            self.timesync_rtt_ns = rtt
            return True
        return False
