"""``agro bench --soak MINUTES``: served real-time throws back to back (a benchmark, not a test).

Inside the private network namespace: one ``agro hil serve --repeat N`` and one ``agro run``
(:func:`hil.runners.realtime.run_served`), N = the throws that fit in MINUTES (each: the scenario's run
plus the pause between throws), and, in the same run, a clock-only loop in a process of its own
(absolute-deadline ``clock_nanosleep`` at 1 kHz, no work, SCHED_FIFO below the firmware, no CPU
pinning and no spinning, so it takes nothing from the two processes under test): the stalls it
counts (ticks later than one period) are the machine's own, to hold the firmware's overruns
against.

Reported: throws flown / passed (and the share that met the outcome), firmware overruns (agro
run's own count), serve's late ticks, the clock-only loop's stalls and worst lateness, frames
lost (Σ over the throws), and a cause for every throw that missed its outcome: ``rig stall``
when serve's MAVLink went out ``rig_stall_ms`` late or more during that throw (from the arm
command on: the simulated robot's stall, enough on its own to fault the firmware), else the
outcome's own why (the firmware's). After a throw that faulted, agro run gets SIGUSR2 (clear
fault) as an operator would clear it before the next throw; serve re-arms it.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import re
import time
from collections import Counter
from typing import Any

from firmware_py.errors import AgroError
from hil.scenario import Scenario

SOAK_SCENARIO = "paper-realistic"
CLEAR_EVERY_S = 0.1      # SIGUSR2 this often: a fault in the pause between throws is cleared before the arm


def clock_only_stalls(duration_s: float, rate_hz: float, priority: int, out: Any) -> None:
    """Child process: ``duration_s`` of bare 1 kHz deadlines; puts (ticks, stalls, max late ns)."""
    import contextlib
    import gc

    from firmware_py.clock import MonotonicClock

    if priority > 0:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    gc.disable()
    clock = MonotonicClock(0)
    period = round(1e9 / rate_hz)
    n = max(1, math.ceil(duration_s * rate_hz))
    stalls = 0
    worst = 0
    t0 = time.monotonic_ns() + period
    for k in range(n):
        d = t0 + k * period
        clock.sleep_until(d)
        late = time.monotonic_ns() - d
        if late > period:
            stalls += 1
        if late > worst:
            worst = late
    out.put((n, stalls, worst))


def run_soak(config_path: str | None, sc: Scenario, minutes: float, rate_hz: float,
             sched_priority: int) -> dict[str, Any]:
    """The soak (must already be inside the private namespace); one JSON-able dict."""
    from hil.runners.realtime import run_served
    from hil.runners.serve import GAP_S, ServeArgumentError

    if not (0.0 < minutes <= 24 * 60):
        raise ServeArgumentError(f"--soak: expected minutes in (0, 1440], found {minutes:g}")
    throws = max(1, math.floor(minutes * 60.0 / (sc.run_s + GAP_S)))
    ctx = mp.get_context("fork")
    q: Any = ctx.Queue()
    expected_s = throws * (sc.run_s + GAP_S) + 5.0
    baseline = ctx.Process(target=clock_only_stalls, name="agro-soak-clock",
                           args=(expected_s, rate_hz, max(1, sched_priority - 20), q))
    wall0 = time.monotonic()
    load0 = os.getloadavg()[0]
    baseline.start()
    try:
        res = run_served(config_path, sc, repeat=throws, clear_faults_every_s=CLEAR_EVERY_S)
    finally:
        baseline.join(timeout=expected_s + 30.0)
        if baseline.is_alive():
            baseline.terminate()
    wall = time.monotonic() - wall0
    if q.empty():
        raise AgroError("soak: the clock-only loop sent no result")
    ticks, stalls, worst = q.get()
    s = res.summary
    per = s.get("throws", [])
    failed = [{"throw": t.get("throw", i + 1), "cause": throw_cause(t)} for i, t in enumerate(per)
              if not t["passed"]]
    return {
        "soak_minutes": minutes,
        "scenario": sc.name,
        "wall_s": round(wall, 1),
        "throws_planned": throws,
        "throws_flown": len(per),
        "throws_passed": sum(1 for t in per if t["passed"]),
        "met_pct": round(100.0 * sum(1 for t in per if t["passed"]) / len(per), 2) if per else None,
        "rig_stalls": sum(1 for f in failed if f["cause"].startswith("rig stall")),
        "failed": failed,
        "cause_counts": dict(Counter(re.sub(r"[0-9.]+", "N", f["cause"].split(";")[0]) for f in failed)),
        "outcomes": sorted({t["outcome"] for t in per}),
        "why_counts": dict(Counter(re.sub(r"[0-9.]+", "N", t["why"].split(";")[0]) for t in per
                                   if not t["passed"])),
        "firmware_overruns": s["firmware"]["overruns"],
        "firmware_exit_code": s["firmware"]["exit_code"],
        "serve_late_ticks": sum(t.get("serve_late_ticks", 0) for t in per),
        "clock_only_ticks": ticks,
        "clock_only_stalls": stalls,
        "clock_only_max_late_ms": round(worst / 1e6, 3),
        "frames_lost": sum(t["frames_lost"] for t in per),
        "frames_from_firmware": sum(t["frames"]["received_from_firmware"] for t in per),
        "loadavg_1min": round(os.getloadavg()[0], 2),
        "loadavg_1min_start": round(load0, 2),
    }


def throw_cause(t: dict[str, Any]) -> str:
    """Why one served throw missed its outcome: the rig's stall if serve stalled during it, else
    the outcome's why (what the firmware did, seen on the wire)."""
    if t.get("rig_stalled"):
        return (f"rig stall: serve {t.get('serve_max_send_late_ms')} ms late at "
                f"{t.get('serve_max_send_late_at_ms')} ms (stall at {t.get('rig_stall_ms')} ms, first at "
                f"{t.get('serve_first_stall_at_ms')} ms); {t['why']}")
    return f"firmware: {t['why']}"


def format_soak(r: dict[str, Any]) -> str:
    causes = r.get("cause_counts") or {}
    return "\n".join([
        f"soak {r['soak_minutes']:g} min ({r['wall_s']} s), scenario {r['scenario']}: "
        f"{r['throws_flown']} of {r['throws_planned']} throws flown, {r['throws_passed']} passed "
        f"(outcomes {', '.join(r['outcomes'])})",
        f"  firmware overruns {r['firmware_overruns']}   machine stalls (clock-only loop) "
        f"{r['clock_only_stalls']} of {r['clock_only_ticks']} ticks, "
        f"worst {r['clock_only_max_late_ms']} ms   "
        f"serve late ticks {r['serve_late_ticks']}",
        f"  frames lost {r['frames_lost']} of {r['frames_from_firmware']} from the firmware   "
        f"load average {r.get('loadavg_1min_start', '?')} at the start, {r['loadavg_1min']} at the end",
        f"  met the outcome {r.get('met_pct')} %; rig stalls {r.get('rig_stalls', 0)}",
        *(f"  {n} x {c}" for c, n in sorted(causes.items(), key=lambda kv: -kv[1])),
    ])
