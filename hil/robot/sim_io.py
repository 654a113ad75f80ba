"""In-process simulated IMU and motor driver: the firmware's I/O without a bus or a link.

The python-can way: besides the real backends (``drivers.mavlink_imu.MavlinkImu``, the ODrive
and MIT drivers) there is one simulated backend of each interface, here. The loop benchmark
(``agro bench``, :mod:`hil.bench.firmware_loop`) and the firmware tests use the same two classes:

- :class:`SimImu` (an :class:`~drivers.imu.ImuSource`): an autopilot with its own sample clock.
  Sample k is due at t_k = ``start_ns`` + k · ``period_ns`` of the clock the poller passes in
  (simulated or monotonic time); a poll at ``now_ns`` ≥ the next due t_k delivers the newest
  due sample, received "now", and a poll before it delivers nothing — so a loop locked to
  the IMU waits for it like for a real link, and a fixed grid on the same period sees one
  fresh sample per step. Samples that fall due while ``deliver`` is False are lost.
  :meth:`SimImu.next_sample_ns` is the next t_k (``SimClock.next_event`` in lockstep). By
  default the sample holds the values in ``attitude_rad`` / ``rates_rad_s`` /
  ``accel_m_s2`` (the paper's initial attitude, at rest, 1 g); with ``wobble=True`` a slow
  wobble (period 1000 samples: attitude 0.2 · sin(2π k/1000), rates 1.2 · sin, specific
  force −0.5 m/s² on z, i.e. falling), written in place. Faults are scripted by setting attributes between
  cycles: ``deliver`` / ``deliver_accel`` False (the stream goes stale), ``fault`` (the
  source's ``fault_reason``), ``raise_on_poll``.
- :class:`SimDriver` (a :class:`~drivers.motor.MotorDriver`): always ready, feedback fresh:
  each ``poll(now_ns)`` stamps every axis's position and velocity as received at ``now_ns``
  (set ``live_feedback`` False, or write ``AxisFeedback.pos_rx_ns`` / ``vel_rx_ns`` after
  the poll, to script stale feedback).
  ``record=True`` keeps every torque command with its time stamp in ``sent`` (tests);
  ``record=False`` packs each axis' torque into a preallocated 8-byte CANSimple
  Set_Input_Torque payload instead (the benchmark: a step that allocates nothing). Faults:
  ``fault``, ``is_ready``, ``raise_on_send`` (+ ``fail_sets_fault``), ``fault_after_send``,
  ``raise_on_poll``, ``safe_stop_raises``; ``on_send(now_ns)`` runs inside each send.

:func:`sim_io` builds the IMU and one driver per (bus, protocol) group of a config, steering
joints at the nominal angles.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from drivers.cansimple import F32_PAD, AxisState
from drivers.imu import ImuSample, ImuSource, ImuStats
from drivers.motor import AxisFeedback, MotorDriver
from firmware_py.config import Config

G0_M_S2 = 9.80665
_WOBBLE_RAD_PER_SAMPLE = 2.0 * math.pi / 1000.0


class SimImu(ImuSource):
    """An attitude/rates/accel sample once per ``period_ns`` of the poller's clock (module docstring)."""

    def __init__(self, wobble: bool = False, period_ns: int = 1_000_000, start_ns: int = 0) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns: expected > 0, found {period_ns}")
        self.period_ns = int(period_ns)
        self.start_ns = int(start_ns)
        self._next_ns = self.start_ns          # t_k of the next sample not yet handed out
        self.stats = ImuStats()
        self.wobble = wobble
        self.attitude_rad = [math.radians(-22.5), math.radians(22.5), 0.0]
        self.rates_rad_s = [0.0, 0.0, 0.0]
        self.accel_m_s2 = [0.0, 0.0, G0_M_S2]     # at rest, 1 g
        self.deliver = True                   # False: nothing new arrives (goes stale)
        self.deliver_accel = True
        self.fault = ""
        self.raise_on_poll: Exception | None = None
        self.opened = 0
        self.closed = 0
        self.polls = 0

    def open(self) -> None:
        self.opened += 1

    def next_sample_ns(self) -> int:
        """t_k of the next sample not yet handed out (it is visible from then on)."""
        return self._next_ns

    def poll(self, now_ns: int, sample: ImuSample) -> int:
        self.polls += 1
        if self.raise_on_poll is not None:
            raise self.raise_on_poll
        if now_ns < self._next_ns:
            return 0
        k = (now_ns - self.start_ns) // self.period_ns      # newest due sample
        self._next_ns = self.start_ns + (k + 1) * self.period_ns
        if not self.deliver:
            return 0
        if self.wobble:
            s = math.sin((k % 1000) * _WOBBLE_RAD_PER_SAMPLE)
            a = sample.attitude_rad
            a[0] = 0.2 * s
            a[1] = -0.2 * s
            a[2] = 0.05 * s
            r = sample.rates_rad_s
            r[0] = 1.2 * s
            r[1] = -1.2 * s
            r[2] = 0.3 * s
            acc = sample.accel_m_s2
            acc[0] = 0.0
            acc[1] = 0.0
            acc[2] = -0.5
        else:
            sample.attitude_rad[:] = self.attitude_rad
            sample.rates_rad_s[:] = self.rates_rad_s
        sample.attitude_rx_ns = now_ns
        sample.updates += 1
        if self.deliver_accel:
            if not self.wobble:
                sample.accel_m_s2[:] = self.accel_m_s2
            sample.accel_rx_ns = now_ns
        self.stats.received += 1
        return 1

    def fault_reason(self) -> str:
        return self.fault

    def close(self) -> None:
        self.closed += 1


class SimDriver(MotorDriver):
    """Always ready (unless told otherwise); records or packs every command (module docstring)."""

    def __init__(self, names: Sequence[str], steer_pos_rad: Sequence[float] | None = None, *,
                 record: bool = True) -> None:
        self.names = tuple(names)
        self.feedback = tuple(AxisFeedback() for _ in self.names)
        for i, f in enumerate(self.feedback):
            f.pos_rx_ns = 0
            f.vel_rx_ns = 0
            f.heartbeat_rx_ns = 0
            f.axis_state = AxisState.CLOSED_LOOP_CONTROL
            if steer_pos_rad is not None:
                f.pos_rad = steer_pos_rad[i]
        self.record = record
        self.sent: list[tuple[int, tuple[float, ...]]] = []
        self._bufs = tuple(bytearray(8) for _ in self.names)
        self.frames = 0
        self.fault = ""
        self.is_ready = True
        self.raise_on_send: Exception | None = None
        self.fail_sets_fault = ""             # a failing send also makes fault_reason report this
        self.fault_after_send = ""            # a non-zero send silently fails and reports this fault
        self.raise_on_poll: Exception | None = None
        self.live_feedback = True             # poll stamps every value as received now
        self.started = 0
        self.stopped = 0
        self.on_send: Callable[[int], object] | None = None   # run inside send (e.g. to burn sim time)
        self.safe_stop_raises = False

    def start(self, now_ns: int) -> None:
        self.started += 1

    @property
    def ready(self) -> bool:
        return self.is_ready

    def poll(self, now_ns: int) -> int:
        if self.raise_on_poll is not None:
            raise self.raise_on_poll
        if self.live_feedback:
            for f in self.feedback:
                f.pos_rx_ns = now_ns
                f.vel_rx_ns = now_ns
        return 0

    def send_torques(self, torques_nm: Sequence[float], now_ns: int) -> None:
        if self.fault_after_send and any(t != 0.0 for t in torques_nm):
            self.fault = self.fault_after_send     # e.g. bus-off found while sending; frame lost
            return
        if self.raise_on_send is not None:
            if self.fail_sets_fault:
                self.fault = self.fail_sets_fault
            raise self.raise_on_send
        if self.on_send is not None:
            self.on_send(now_ns)
        if self.record:
            self.sent.append((now_ns, tuple(torques_nm)))
        else:
            bufs = self._bufs
            for i in range(len(bufs)):
                F32_PAD.pack_into(bufs[i], 0, torques_nm[i])   # the real driver's Set_Input_Torque layout
        self.frames += len(self.names)

    def fault_reason(self, now_ns: int) -> str:
        return self.fault

    def safe_stop(self) -> None:
        self.stopped += 1
        if self.record:
            self.sent.append((-1, (0.0,) * len(self.names)))
        if self.safe_stop_raises:
            raise OSError("bus gone")


def sim_io(cfg: Config, *, wobble: bool = True, record: bool = False) -> tuple[SimImu, list[MotorDriver]]:
    """A :class:`SimImu` sampling at ``imu.attitude_rate_hz`` and one :class:`SimDriver` per
    (bus, protocol) group of ``cfg``, the steering joints at the nominal angles (defaults: the
    benchmark's wobble, nothing recorded)."""
    groups: dict[tuple[str, str], list[str]] = {}
    for m in cfg.motors:
        groups.setdefault((m.bus, m.protocol), []).append(m.name)
    d1, d2 = (math.radians(v) for v in cfg.robot.steer_deg)
    nominal = {"steer1": d1, "steer2": d2, "steer3": d1, "steer4": d2}
    drivers: list[MotorDriver] = [SimDriver(names, [nominal.get(n, 0.0) for n in names], record=record)
                                  for names in groups.values()]
    return SimImu(wobble=wobble, period_ns=round(1e9 / cfg.imu.attitude_rate_hz)), drivers


__all__ = ["SimDriver", "SimImu", "sim_io"]
