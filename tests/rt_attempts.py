"""The retry policy of the real-time tests, and the table of every attempt printed at the end of
the run (tests/conftest.py's terminal summary).

Policy (:func:`fly`): at most :data:`ATTEMPTS` served flights per test.

- an attempt that meets its acceptance ends the test (``pass``);
- an attempt that missed it because somebody stalled is retried: ``rig stall`` (the simulated
  robot's MAVLink went out late by at least ``rig_stall_ms``, enough on its own to fault the
  firmware: not a firmware failure) or ``firmware stall`` (agro run's own loop woke or stepped
  that late while the rig did not: the machine starved it);
- an attempt that missed it while nobody stalled is a ``firmware failure``: the test fails at
  once, with no retry;
- :data:`ATTEMPTS` stalled attempts in a row fail the test too ("the machine could not host the
  rig"), each with its cause.

Who stalled is judged by :func:`hil.runners.realtime.attempt_cause` from serve's and agro run's own
figures (never from the outcome alone).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hil.runners.realtime import attempt_cause

ATTEMPTS = 4


@dataclass(frozen=True)
class Attempt:
    test: str
    n: int
    verdict: str
    cause: str
    load_1min: float


ATTEMPTS_SEEN: list[Attempt] = []


def fly(test: str, attempt: Callable[[], dict[str, Any]], meets: Callable[[dict[str, Any]], str]
        ) -> tuple[dict[str, Any] | None, list[Attempt]]:
    """Run ``attempt()`` under the policy above; (the summary that met, every attempt) or
    (None, every attempt) when the test must fail. ``meets(summary)``: '' or why not."""
    mine: list[Attempt] = []
    for n in range(1, ATTEMPTS + 1):
        s = attempt()
        verdict, cause = attempt_cause(s, meets(s))
        a = Attempt(test, n, verdict, cause, round(os.getloadavg()[0], 2))
        mine.append(a)
        ATTEMPTS_SEEN.append(a)
        if verdict == "pass":
            return s, mine
        if verdict == "firmware failure":
            return None, mine
    return None, mine


def failure_text(test: str, mine: list[Attempt]) -> str:
    last = mine[-1].verdict if mine else "no attempt"
    head = (f"{test}: a firmware failure with no stall (attempt {len(mine)})" if last == "firmware failure"
            else f"{test}: all {len(mine)} attempts stalled; the machine could not host the rig")
    return head + "".join(f"\n  attempt {a.n}: {a.verdict}: {a.cause} (load {a.load_1min})" for a in mine)


def table() -> list[str]:
    """One line per attempt of this run, and the count per verdict ([] when none ran)."""
    if not ATTEMPTS_SEEN:
        return []
    lines = [f"{a.test} attempt {a.n}: {a.verdict} (load {a.load_1min}): {a.cause}" for a in ATTEMPTS_SEEN]
    counts: dict[str, int] = {}
    for a in ATTEMPTS_SEEN:
        counts[a.verdict] = counts.get(a.verdict, 0) + 1
    lines.append("attempts: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    return lines
