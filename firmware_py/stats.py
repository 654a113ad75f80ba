"""Loop counters with preallocated sample rings (no allocation per cycle).

The loop calls :meth:`LoopStats.record` once per cycle with three integers
(period error, step compute time, IMU sample age, all ns). They go into fixed-size
``array('q')`` rings (the last ``capacity`` cycles) plus running maxima over the whole
run. Percentiles are computed off the real-time path (:meth:`summary`, status thread
or exit), by copying and sorting the ring.

Definitions:
- period error = actual start of step k − its absolute deadline start + k·period (≥ 0);
- step time    = time from the start of a step to its end (compute, incl. I/O calls);
- overrun      = a deadline that passed before the previous step finished (counted per
  missed deadline); ``consecutive_overruns`` counts cycles in a row that overran.
- IMU age      = now − receive time of the attitude sample the step used.
"""

from __future__ import annotations

import math
from array import array

from drivers.timebase import NEVER_NS

_NO_AGE = NEVER_NS  # ImuSample's "never received" age


def _percentile_sorted(values: list[int], q: float) -> int:
    """Nearest-rank percentile of already sorted values (q in [0, 100])."""
    if not values:
        return 0
    k = max(0, min(len(values) - 1, math.ceil(q / 100.0 * len(values)) - 1))
    return values[k]


class LoopStats:
    """Counters of the control loop; ``record`` is O(1) and allocation-free."""

    __slots__ = ("_age", "_err", "_i", "_n", "_step", "capacity", "consecutive_overruns", "cycles",
                 "max_consecutive_overruns", "max_imu_age_ns", "max_period_error_ns", "max_step_ns",
                 "overrun_cycles", "overruns")

    def __init__(self, capacity: int = 65536) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: expected an integer >= 1, found {capacity}")
        self.capacity = capacity
        self._err = array("q", bytes(8 * capacity))
        self._step = array("q", bytes(8 * capacity))
        self._age = array("q", bytes(8 * capacity))
        self._i = 0
        self._n = 0
        self.cycles = 0
        self.overruns = 0                 # missed deadlines
        self.overrun_cycles = 0           # cycles that overran (one may miss several deadlines)
        self.consecutive_overruns = 0
        self.max_consecutive_overruns = 0
        self.max_period_error_ns = 0
        self.max_step_ns = 0
        self.max_imu_age_ns = 0

    def record(self, period_error_ns: int, step_ns: int, imu_age_ns: int) -> None:
        """One cycle's timings (ns). An IMU that never delivered is recorded as age −1."""
        i = self._i
        self._err[i] = period_error_ns
        self._step[i] = step_ns
        if imu_age_ns >= _NO_AGE:
            imu_age_ns = -1
        self._age[i] = imu_age_ns
        i += 1
        self._i = 0 if i == self.capacity else i
        if self._n < self.capacity:
            self._n += 1
        self.cycles += 1
        if period_error_ns > self.max_period_error_ns:
            self.max_period_error_ns = period_error_ns
        if step_ns > self.max_step_ns:
            self.max_step_ns = step_ns
        if imu_age_ns > self.max_imu_age_ns:
            self.max_imu_age_ns = imu_age_ns

    def overrun(self, missed_deadlines: int) -> None:
        """The step that just ended overran ``missed_deadlines`` ≥ 1 deadlines."""
        self.overruns += missed_deadlines
        self.overrun_cycles += 1
        self.consecutive_overruns += 1
        if self.consecutive_overruns > self.max_consecutive_overruns:
            self.max_consecutive_overruns = self.consecutive_overruns

    def on_time(self) -> None:
        """The step that just ended finished before the next deadline."""
        self.consecutive_overruns = 0

    # ------------------------------------------------------ off the RT path ---
    def _window(self, ring: array[int]) -> list[int]:
        n = self._n
        if n < self.capacity:
            return sorted(ring[:n])
        return sorted(ring)

    def summary(self) -> dict[str, object]:
        """Counters and p50/p99/max (µs) of the last ``capacity`` cycles; max over the whole run."""
        err = self._window(self._err)
        step = self._window(self._step)
        age = [a for a in self._window(self._age) if a >= 0]

        def us(v: int) -> float:
            return round(v / 1000.0, 3)

        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "overrun_cycles": self.overrun_cycles,
            "max_consecutive_overruns": self.max_consecutive_overruns,
            "window_cycles": len(err),
            "period_error_us": {"p50": us(_percentile_sorted(err, 50)),
                                "p99": us(_percentile_sorted(err, 99)), "max": us(self.max_period_error_ns)},
            "step_us": {"p50": us(_percentile_sorted(step, 50)), "p99": us(_percentile_sorted(step, 99)),
                        "max": us(self.max_step_ns)},
            "imu_age_us": {"p50": us(_percentile_sorted(age, 50)), "p99": us(_percentile_sorted(age, 99)),
                           "max": us(self.max_imu_age_ns)} if age else None,
        }

    def one_line(self) -> str:
        """The exit report: counters and percentiles on one line."""
        s = self.summary()
        pe, st = s["period_error_us"], s["step_us"]
        assert isinstance(pe, dict) and isinstance(st, dict)
        age = s["imu_age_us"]
        age_txt = (f"imu age p50/p99/max {age['p50']}/{age['p99']}/{age['max']} us"
                   if isinstance(age, dict) else "imu age n/a (no sample)")
        return (f"cycles {s['cycles']}, overruns {s['overruns']}, "
                f"period error p50/p99/max {pe['p50']}/{pe['p99']}/{pe['max']} us, "
                f"step p50/p99/max {st['p50']}/{st['p99']}/{st['max']} us, {age_txt}")


class StepParts:
    """What each step's parts cost (ns) and how many frames it moved, in preallocated rings.

    ``parts``: names of the step's parts (``mavlink_poll``, ``drain.<bus>``, ``send``, ``capture``,
    ``telemetry``, ``compute`` — see :class:`~firmware_py.firmware.Firmware`); ``counts``: names
    of per-step frame counts (``rx.<bus>``, ``tx``). The step writes one value per name into the
    preallocated lists :attr:`part_ns` / :attr:`count` and calls :meth:`record` (O(1), no
    allocation). Percentiles (:meth:`summary`) are computed off the real-time path."""

    __slots__ = ("_counts", "_i", "_n", "_parts", "capacity", "count", "count_names", "max_count",
                 "max_part_ns", "part_names", "part_ns")

    def __init__(self, parts: tuple[str, ...], counts: tuple[str, ...], capacity: int = 65536) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: expected an integer >= 1, found {capacity}")
        self.capacity = capacity
        self.part_names = parts
        self.count_names = counts
        self.part_ns = [0] * len(parts)
        self.count = [0] * len(counts)
        self.max_part_ns = [0] * len(parts)
        self.max_count = [0] * len(counts)
        self._parts = [array("q", bytes(8 * capacity)) for _ in parts]
        self._counts = [array("q", bytes(8 * capacity)) for _ in counts]
        self._i = 0
        self._n = 0

    def index(self, name: str) -> int:
        return self.part_names.index(name)

    def record(self) -> None:
        """Store this step's :attr:`part_ns` and :attr:`count`."""
        i = self._i
        pv, mp = self.part_ns, self.max_part_ns
        for k, ring in enumerate(self._parts):
            v = pv[k]
            ring[i] = v
            if v > mp[k]:
                mp[k] = v
        cv, mc = self.count, self.max_count
        for k, ring in enumerate(self._counts):
            v = cv[k]
            ring[i] = v
            if v > mc[k]:
                mc[k] = v
        i += 1
        self._i = 0 if i == self.capacity else i
        if self._n < self.capacity:
            self._n += 1

    @property
    def steps(self) -> int:
        """Steps in the window."""
        return self._n

    def _sorted(self, ring: array[int]) -> list[int]:
        return sorted(ring[:self._n]) if self._n < self.capacity else sorted(ring)

    def summary(self) -> dict[str, object]:
        """``{"parts_us": {name: {p50, p99, max}}, "frames_per_step": {name: {p50, p99, max}},
        "steps": n}`` over the last ``capacity`` steps (max over the whole run)."""
        parts: dict[str, dict[str, float]] = {}
        for k, name in enumerate(self.part_names):
            v = self._sorted(self._parts[k])
            parts[name] = {"p50": round(_percentile_sorted(v, 50) / 1000.0, 3),
                           "p99": round(_percentile_sorted(v, 99) / 1000.0, 3),
                           "max": round(self.max_part_ns[k] / 1000.0, 3)}
        counts: dict[str, dict[str, int]] = {}
        for k, name in enumerate(self.count_names):
            v = self._sorted(self._counts[k])
            counts[name] = {"p50": _percentile_sorted(v, 50), "p99": _percentile_sorted(v, 99),
                            "max": self.max_count[k]}
        return {"steps": self._n, "parts_us": parts, "frames_per_step": counts}

    def one_line(self) -> str:
        """'step parts p50/p99/max us: mavlink_poll 9/20/41, drain.can0 30/80/400, ...; frames/step
        p50/max: rx.can0 16/40, tx 8/8'."""
        s = self.summary()
        parts = s["parts_us"]
        counts = s["frames_per_step"]
        assert isinstance(parts, dict) and isinstance(counts, dict)
        p = ", ".join(f"{n} {v['p50']:g}/{v['p99']:g}/{v['max']:g}" for n, v in parts.items())
        c = ", ".join(f"{n} {v['p50']}/{v['max']}" for n, v in counts.items())
        return f"step parts p50/p99/max us: {p}; frames/step p50/max: {c}"
