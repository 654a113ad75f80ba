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
Besides the two calls every clock has, :class:`Clock` declares what the loop may ask of a
simulated one, with defaults for a real clock, so the loop calls them directly:

- ``simulated``: True when time moves only through ``sleep_until``/``advance`` (lockstep). The
  loop then drains telemetry synchronously (deterministic runs) and never blocks on the IMU.
  Default False.
- ``advance(dt_ns)``: let time pass by dt (models compute time inside a step). Default:
  ``sleep_until(now_ns() + dt_ns)``.
- ``next_event()``: when the simulated world next has something for the firmware (the IMU
  simulator's next visible frame), or a time not after now (:data:`NO_EVENT`) when it does not
  know. The IMU-triggered loop jumps there instead of polling every ``loop.imu_trigger_poll_us``
  — fewer, larger steps, and the same deterministic result on every run. ``SimClock.next_event``
  is set by the HIL; the default knows nothing.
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


NO_EVENT = -1            # next_event(): nothing known ahead (any time not after now means the same)


@runtime_checkable
class Clock(Protocol):
    """What the loop needs from time: two calls, and three with defaults (module docstring).

    A clock class names :class:`Clock` as its base to inherit the defaults.
    """

    simulated: bool = False

    def now_ns(self) -> int:
        """Current time in nanoseconds (monotonic)."""
        ...

    def sleep_until(self, deadline_ns: int) -> None:
        """Return at (not before) ``deadline_ns``; return at once when it has passed."""
        ...

    def advance(self, dt_ns: int) -> None:
        """Let time pass by ``dt_ns``: ``sleep_until(now_ns() + dt_ns)``."""
        if dt_ns < 0:
            raise ValueError(f"dt_ns: expected >= 0, found {dt_ns}")
        self.sleep_until(self.now_ns() + dt_ns)

    def next_event(self) -> int:
        """When the world next has input for the firmware; :data:`NO_EVENT` when unknown."""
        return NO_EVENT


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


class MonotonicClock(Clock):
    """CLOCK_MONOTONIC with absolute sleeps: clock_nanosleep(TIMER_ABSTIME) then a short spin.

    ``spin_ns``: the coarse sleep ends this long before the deadline; the rest is a busy
    wait. 0 means sleep all the way (lowest CPU use, kernel wake-up jitter remains).
    """

    now_ns: Callable[[], int]               # time.monotonic_ns, bound in __init__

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


def _no_event() -> int:
    return NO_EVENT


class SimClock(Clock):
    """A simulated clock advanced only by ``sleep_until`` (or :meth:`advance`).

    ``on_advance(t0_ns, t1_ns)`` runs before the time moves from t0 to t1: the HIL
    integrates the plant and runs the simulated drivers/IMU over that interval.
    A deadline in the past (an overrun) returns at once without calling it.
    ``next_event``: replace it with the simulated world's own (module docstring).
    """

    simulated = True
    next_event: Callable[[], int]

    def __init__(self, start_ns: int = 0, on_advance: Callable[[int, int], None] | None = None) -> None:
        self._now_ns = int(start_ns)
        self.on_advance = on_advance
        self.next_event = _no_event

    def now_ns(self) -> int:
        return self._now_ns

    def sleep_until(self, deadline_ns: int) -> None:
        if deadline_ns > self._now_ns:
            cb = self.on_advance
            if cb is not None:
                cb(self._now_ns, deadline_ns)
            self._now_ns = deadline_ns


__all__ = ["CLOCK_MONOTONIC", "NO_EVENT", "TIMER_ABSTIME", "Clock", "MonotonicClock", "SimClock"]
