"""Per-cycle telemetry: a preallocated ring written by the step, drained off the RT path.

The step fills the next :class:`CycleRecord` of a :class:`TelemetryRing` in place
(copying floats into preallocated lists; nothing is allocated) and commits it. A
:class:`TelemetryWriter` thread — mostly blocked in ``Event.wait`` — drains committed
records into a :class:`Recorder` (:mod:`drivers.flightlog` writes the flight log). Lockstep runs
drain synchronously (:meth:`TelemetryRing.drain`) so a run is deterministic.

Single producer (the loop) / single consumer (the writer): ``head`` is written only by
the producer after the record is complete, ``tail`` only by the consumer after it is
done with a record. When the ring is full the producer drops the record and counts it
(``dropped``): the loop never waits on the writer.

A :class:`Recorder` must copy what it needs from the record before returning: the slot
is reused once the ring wraps around.
"""

from __future__ import annotations

import threading
from typing import Protocol


class CycleRecord:
    """One control cycle, as recorded (SI units, allocator order for actuators)."""

    __slots__ = ("actuator_nm", "attitude_rad", "body_cmd_nm", "cycle", "est_attitude_rad", "est_rates_rad_s",
                 "fault_code", "imu_age_ns", "limit_flags", "overruns", "rates_rad_s", "sat_scale", "state",
                 "steer_rad", "t_ns", "wheel_speed_rad_s")

    def __init__(self) -> None:
        self.t_ns = 0                                 # cycle time (firmware clock)
        self.cycle = 0                                # cycle index since start
        self.state = 0                                # State value
        self.fault_code = 0                           # FaultCode value (latched while FAULT)
        self.attitude_rad = [0.0, 0.0, 0.0]           # roll, pitch, yaw of the latest IMU sample (raw)
        self.rates_rad_s = [0.0, 0.0, 0.0]            # body rates of the latest IMU sample (raw)
        self.est_attitude_rad = [0.0, 0.0, 0.0]       # roll, pitch, yaw the law used (the estimator's
        self.est_rates_rad_s = [0.0, 0.0, 0.0]        # output; the raw sample without one) and its rates
        self.body_cmd_nm = [0.0, 0.0, 0.0]            # commanded body torque after the body clamp
        self.actuator_nm = [0.0] * 8                  # [hub1..4, steer1..4] sent to the drivers
        self.steer_rad = [0.0, 0.0]                   # δ1, δ2 used by model and allocator
        self.wheel_speed_rad_s = [0.0] * 4            # hub1..4 measured, relative to the body: what the
                                                      # law's momentum budget read (AxisModel), NaN = none
        self.sat_scale = 1.0                          # allocator scale s (< 1: saturated)
        self.limit_flags = 0                          # limits.NONFINITE | WHEEL_SPEED | CLAMPED
        self.overruns = 0                             # missed deadlines so far
        self.imu_age_ns = -1                          # attitude age at the step, -1 none yet

    def as_dict(self) -> dict[str, object]:
        return {k: (list(v) if isinstance(v, list) else v) for k in self.__slots__
                for v in (getattr(self, k),)}


class Recorder(Protocol):
    """Where a flight is recorded. Every method must be non-blocking (copy into a buffer)."""

    def can_frame(self, t_ns: int, bus: str, arbitration_id: int, data: bytes, is_rx: bool) -> None: ...

    def mavlink(self, t_ns: int, raw: bytes) -> None: ...

    def cycle(self, rec: CycleRecord) -> None: ...

    def close(self) -> None: ...


class TelemetryRing:
    """Fixed array of records; ``slot``/``commit`` on the loop side, ``drain`` on the other."""

    __slots__ = ("_recs", "capacity", "dropped", "head", "tail")

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"loop.telemetry_ring: expected an integer >= 1, found {capacity}")
        self.capacity = capacity
        self._recs = tuple(CycleRecord() for _ in range(capacity))
        self.head = 0       # records committed (producer)
        self.tail = 0       # records consumed (consumer)
        self.dropped = 0

    def slot(self) -> CycleRecord | None:
        """The record to fill next, or None (and counted as dropped) when the ring is full."""
        if self.head - self.tail >= self.capacity:
            self.dropped += 1
            return None
        return self._recs[self.head % self.capacity]

    def commit(self) -> None:
        """Publish the record returned by the last :meth:`slot`."""
        self.head += 1

    def pending(self) -> int:
        return self.head - self.tail

    def latest(self) -> CycleRecord | None:
        """The newest committed record (for status display; may be overwritten any time)."""
        return self._recs[(self.head - 1) % self.capacity] if self.head else None

    def drain(self, recorder: Recorder | None, max_records: int | None = None) -> int:
        """Hand pending records to ``recorder`` (oldest first); return how many."""
        n = 0
        head = self.head
        while self.tail < head and (max_records is None or n < max_records):
            if recorder is not None:
                recorder.cycle(self._recs[self.tail % self.capacity])
            self.tail += 1
            n += 1
        return n


class TelemetryWriter:
    """A thread that drains a ring into a recorder every ``interval_s`` (never on the RT path)."""

    def __init__(self, ring: TelemetryRing, recorder: Recorder, interval_s: float = 0.005) -> None:
        self.ring = ring
        self.recorder = recorder
        self.interval_s = interval_s
        self.errors = 0
        self.last_error = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="agro-telemetry", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._drain_once()
        self._drain_once()

    def _drain_once(self) -> None:
        try:
            self.ring.drain(self.recorder)
        except Exception as exc:  # a broken recorder must not take the firmware down
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            self.ring.tail = self.ring.head

    def stop(self, timeout_s: float = 2.0) -> None:
        """Drain what is left and stop the thread."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
