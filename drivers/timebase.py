"""Time stamps that mean "never": one constant for every clock in the loop.

Times are integer nanoseconds of CLOCK_MONOTONIC (or of a simulated clock that starts at 0).
:data:`NEVER_NS` = 2^62 ns (about 146 years) is farther than any flight lasts, and small enough
that adding a monotonic time or a period to it, or subtracting it from one, stays inside a signed
64-bit integer:

- an *age* of ``NEVER_NS`` (or more) means "nothing received yet" (``ImuSample.attitude_age_ns``);
- a *deadline* of ``NEVER_NS`` means "not scheduled";
- a *time* of ``-NEVER_NS`` means "infinitely long ago" (nothing expected yet).

Tests for "never" compare against :data:`NEVER_NS` (``age >= NEVER_NS``); a value derived from it
(an interval between two "never" stamps) may be checked against :data:`NEVER_THRESHOLD_NS`, half
of it, which no real age reaches either.
"""

from __future__ import annotations

from typing import Final

NEVER_NS: Final = 1 << 62
NEVER_THRESHOLD_NS: Final = 1 << 61

__all__ = ["NEVER_NS", "NEVER_THRESHOLD_NS"]
