"""Clocks for the control loop: real time (CLOCK_MONOTONIC) and simulated (lockstep).

The loop only ever asks a :class:`Clock` two things: ``now_ns()`` and
``sleep_until(deadline_ns)`` with an *absolute* deadline, so the same loop code runs
in real time on the robot and in lockstep with a simulated plant (HIL, replay).

:class:`MonotonicClock`: Python's ``time.sleep`` is relative (a late wake-up is
carried into every following period), so the coarse sleep is libc
``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, deadline − spin)`` through ctypes,
followed by a busy spin on ``time.monotonic_ns()`` (also CLOCK_MONOTONIC on Linux) for
the last ``spin_us`` microseconds, which absorbs the kernel's wake-up latency.

:class:`SimClock`: ``sleep_until(d)`` calls ``on_advance(now, d)`` — where the HIL
advances plant, simulated drivers and IMU over [now, d) — and then sets now = d.
Successive calls therefore hand on_advance contiguous, non-overlapping intervals.
``SimClock.next_event`` (optional, set by the HIL) returns when the simulated world next has
something for the firmware (the IMU simulator's next visible frame): the IMU-triggered loop then
jumps there instead of polling every ``loop.imu_trigger_poll_us`` — fewer, larger steps, and the
same deterministic result on every run.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

CLOCK_MONOTONIC = 1      # <time.h> on Linux
TIMER_ABSTIME = 1
_EINTR = 4


@runtime_checkable
class Clock(Protocol):
    """What the loop needs from time."""

    def now_ns(self) -> int:
        """Current time in nanoseconds (monotonic)."""
        ...

    def sleep_until(self, deadline_ns: int) -> None:
        """Return at (not before) ``deadline_ns``; return at once when it has passed."""
        ...


class _Timespec(ctypes.Structure):
    _fields_ = (("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long))


def _load_clock_nanosleep() -> Callable[..., int] | None:
    """libc's clock_nanosleep, or None where it does not exist (non-Linux)."""
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        fn = libc.clock_nanosleep
    except (OSError, AttributeError):
        return None
    fn.argtypes = (ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.POINTER(_Timespec))
    fn.restype = ctypes.c_int
    return fn


class MonotonicClock:
    """CLOCK_MONOTONIC with absolute sleeps: clock_nanosleep(TIMER_ABSTIME) then a short spin.

    ``spin_ns``: the coarse sleep ends this long before the deadline; the rest is a busy
    wait. 0 means sleep all the way (lowest CPU use, kernel wake-up jitter remains).
    """

    def __init__(self, spin_us: int = 200) -> None:
        if spin_us < 0:
            raise ValueError(f"spin_us: expected an integer >= 0, found {spin_us}")
        self.spin_ns = spin_us * 1000
        self._nanosleep = _load_clock_nanosleep()
        self._ts = _Timespec(0, 0)          # preallocated, reused by every sleep
        self._ts_ref = ctypes.byref(self._ts)
        self.now_ns = time.monotonic_ns     # bound once: one C call per read

    @property
    def has_abs_sleep(self) -> bool:
        """True when libc clock_nanosleep is used (else a relative-sleep fallback)."""
        return self._nanosleep is not None

    def sleep_until(self, deadline_ns: int) -> None:
        now = time.monotonic_ns
        wake_ns = deadline_ns - self.spin_ns
        if wake_ns > now():
            fn = self._nanosleep
            if fn is not None:
                self._ts.tv_sec = wake_ns // 1_000_000_000
                self._ts.tv_nsec = wake_ns % 1_000_000_000
                # Returns 0 or an error number (not -1/errno). EINTR: a signal arrived;
                # sleep again to the same absolute time (the deadline does not drift).
                while fn(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ts_ref, None) == _EINTR:
                    pass
            else:  # pragma: no cover - non-Linux fallback
                remaining = wake_ns - now()
                if remaining > 0:
                    time.sleep(remaining * 1e-9)
        while now() < deadline_ns:
            pass


class SimClock:
    """A simulated clock advanced only by ``sleep_until`` (or :meth:`advance`).

    ``on_advance(t0_ns, t1_ns)`` runs before the time moves from t0 to t1: the HIL
    integrates the plant and runs the simulated drivers/IMU over that interval.
    A deadline in the past (an overrun) returns at once without calling it.
    """

    def __init__(self, start_ns: int = 0, on_advance: Callable[[int, int], None] | None = None) -> None:
        self._now_ns = int(start_ns)
        self.on_advance = on_advance
        self.next_event: Callable[[], int] | None = None   # see the module docstring

    def now_ns(self) -> int:
        return self._now_ns

    def sleep_until(self, deadline_ns: int) -> None:
        if deadline_ns > self._now_ns:
            cb = self.on_advance
            if cb is not None:
                cb(self._now_ns, deadline_ns)
            self._now_ns = deadline_ns

    def advance(self, dt_ns: int) -> None:
        """Let time pass by ``dt_ns`` (e.g. to model compute time inside a step)."""
        if dt_ns < 0:
            raise ValueError(f"dt_ns: expected >= 0, found {dt_ns}")
        self.sleep_until(self._now_ns + dt_ns)


__all__ = ["CLOCK_MONOTONIC", "TIMER_ABSTIME", "Clock", "MonotonicClock", "SimClock"]
