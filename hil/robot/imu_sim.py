"""Simulated autopilot IMU: MAVLink2 ATTITUDE, ATTITUDE_QUATERNION and HIGHRES_IMU from a truth state.

Lockstep API: ``tick(now_ns, attitude_rad, rates_rad_s, specific_force_m_s2)`` first
handles what the firmware sent (SET_MESSAGE_INTERVAL → new stream period + COMMAND_ACK),
then, for every stream whose next sample time t_k = t_0 + k·period is ≤ now_ns, samples
the truth given to this tick, adds noise and bias, encodes the frame and queues it to
become visible at t_k + latency_s (+ a latency spike); finally writes every queued frame
whose visible time is ≤ now_ns to the transport, in order. ``time_boot_ms`` /
``time_usec`` are (t_k − boot_ns) on the sim clock. A tick that falls more than one period
behind skips the missed samples (no burst after a pause).

Measurement model (per message, seeded ``numpy`` generator, fixed draw order):
angle = truth + N(0, attitude_noise_rad), rate = truth + rate_bias + N(0, rate_noise_rad_s),
accel = specific_force + accel_bias + N(0, accel_noise_m_s2). Specific force is what an
accelerometer reads: f = Rᵀ(a − g) in the body frame (FRD, NED world, g = +9.80665 ẑ):
|f| ≈ 9.81 at rest, ≈ 0 in free fall — :func:`specific_force_body` computes it.

Faults (:class:`ImuFault`, active for start_s ≤ now < end_s on the tick clock, seconds =
now_ns / 1e9): DROPOUT (frames generated, sequence numbers used, never delivered → the
firmware sees silence, then a sequence gap), NAN (attitude fields NaN), LATENCY_SPIKE
(value = extra seconds), BAD_CRC (CRC bytes flipped), SEQ_GAP (each frame dropped with
probability value, from a separate RNG so the noise sequence does not change), GARBAGE
(value bytes of random junk each tick).

What real peers do (all off by default, each from its own seeded RNG so the measurement noise
does not change):

* ``heartbeat_rate_hz``: HEARTBEAT (type ``mav_type``, autopilot ``mav_autopilot``) at the first
  tick and then at this rate (0 = none; real autopilots send 1 Hz; the HIL rig turns it on);
* ``clock_drift_ppm``: the autopilot's crystal runs fast by this much: its sample periods are
  period / (1 + ppm·10⁻⁶) on the tick clock and its time stamps (t − boot)·(1 + ppm·10⁻⁶);
* ``ignore_message_interval``: SET_MESSAGE_INTERVAL is neither honoured nor acknowledged (the
  configured default rates stay, e.g. 50 Hz);
* ``foreign_system``: a second MAVLink system on the link (a GCS, a second vehicle, a replayed log)
  sending, with every ATTITUDE of the autopilot, its own ATTITUDE (``foreign_mirror``: the mirror
  image, −angles and −rates) and a 1 Hz HEARTBEAT (``foreign_is_autopilot``: an autopilot's, else a
  GCS's);
* ``duplicate_prob`` / ``reorder_prob``: each datagram is sent twice / swapped with the next one;
* a slow start-up: ``interval_ignore_s`` — SET_MESSAGE_INTERVAL received before this
  sim time is dropped unanswered (the autopilot is still booting: "drop then ack"; the firmware
  re-sends once a second), ``interval_apply_delay_s`` — an accepted request is acknowledged at once
  but the new rate starts this much later ("ack then apply late");
* TIMESYNC (``answer_timesync``, on): a request (tc1 = 0) is answered with tc1 = the autopilot's clock
  (ns since boot, with ``clock_drift_ppm``) and ts1 echoed. The reply goes through the send queue (it
  keeps the sequence order), so it is delivered behind the samples still in the pipeline; the
  simulated *link* is symmetric and the latency is the autopilot's pipeline (sample → send), so tc1
  is stamped at the midpoint of the request's send time (ts1, on this simulator's clock through
  ``wire_clock_offset_ns``) and the reply's delivery, as a handler on a symmetric link would see it;
* ``backlog_s``: at the first tick the link already holds every frame the autopilot sampled over the
  last ``backlog_s`` (a serial port opened while the autopilot streams), written as one chunk;
* large random datagrams: the GARBAGE fault with ``value`` bytes, one datagram per tick while active.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavframe import MAVLINK2_SIGNATURE_BYTES, MAVLINK_IFLAG_SIGNED
from drivers.mavlink_link import MavlinkCodec, MavlinkTransport, PymavlinkTransport, parse_signing_key
from drivers.timebase import NEVER_NS

G0_M_S2 = 9.80665
MSG_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
MSG_ATTITUDE_QUATERNION = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
HIGHRES_FIELDS_ACC_GYRO = 0b111111   # xacc..zacc, xgyro..zgyro updated
_ATTITUDE = mavlink2.MAVLink_attitude_message
_HIGHRES = mavlink2.MAVLink_highres_imu_message
STREAM_IDS = (MSG_ATTITUDE, MSG_ATTITUDE_QUATERNION, MSG_HIGHRES_IMU)
NOISE_BLOCK = 3 * 1024               # standard normals drawn per numpy call (ImuSimulator._noise3)


class ImuFaultKind(StrEnum):
    DROPOUT = "dropout"
    NAN = "nan"
    LATENCY_SPIKE = "latency_spike"
    BAD_CRC = "bad_crc"
    SEQ_GAP = "seq_gap"
    GARBAGE = "garbage"


@dataclass(frozen=True)
class ImuFault:
    """A fault active for start_s ≤ t < end_s (tick clock); ``value`` as the kind needs it."""

    kind: ImuFaultKind
    start_s: float
    end_s: float = math.inf
    value: float = 0.0

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s


@dataclass(frozen=True)
class ImuSimConfig:
    """Stream rates (Hz, 0 = off) before the firmware asks for others, noise, bias, latency."""

    attitude_rate_hz: float = 100.0
    quaternion_rate_hz: float = 0.0
    highres_rate_hz: float = 100.0
    attitude_noise_rad: float = 0.0
    rate_noise_rad_s: float = 0.0
    accel_noise_m_s2: float = 0.0
    rate_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    latency_s: float = 0.0
    seed: int = 0
    system_id: int = 1
    component_id: int = 1            # MAV_COMP_ID_AUTOPILOT1
    signing_key_hex: str = ""
    signing_timestamp: int = 0       # 10 µs units; outgoing signatures start here (+ sim time)
    boot_ns: int = 0                 # sim time of the autopilot's boot (time_boot_ms = 0)
    faults: tuple[ImuFault, ...] = field(default_factory=tuple)
    heartbeat_rate_hz: float = 0.0
    mav_type: int = mavlink2.MAV_TYPE_GROUND_ROVER
    mav_autopilot: int = mavlink2.MAV_AUTOPILOT_PX4
    clock_drift_ppm: float = 0.0
    ignore_message_interval: bool = False
    foreign_system: int = 0          # 0 = no second system on the link
    foreign_component: int = 1
    foreign_mirror: bool = True
    foreign_is_autopilot: bool = True
    duplicate_prob: float = 0.0
    reorder_prob: float = 0.0
    interval_ignore_s: float = 0.0
    interval_apply_delay_s: float = 0.0
    answer_timesync: bool = True
    backlog_s: float = 0.0


def specific_force_body(attitude_rad: Sequence[float], accel_world_m_s2: Sequence[float],
                        g_m_s2: float = G0_M_S2) -> tuple[float, float, float]:
    """f = Rᵀ(a − g): accelerometer reading (body FRD) for inertial acceleration a (NED, g = +z)."""
    r, p, y = attitude_rad
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    vx, vy, vz = accel_world_m_s2[0], accel_world_m_s2[1], accel_world_m_s2[2] - g_m_s2
    # R = Rz(y) Ry(p) Rx(r); body = Rᵀ world
    bx = cp * cy * vx + cp * sy * vy - sp * vz
    by = (sr * sp * cy - cr * sy) * vx + (sr * sp * sy + cr * cy) * vy + sr * cp * vz
    bz = (cr * sp * cy + sr * sy) * vx + (cr * sp * sy - sr * cy) * vy + cr * cp * vz
    return bx, by, bz


def euler_to_quaternion(r: float, p: float, y: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the ZYX Euler angles (roll r, pitch p, yaw y) [rad]."""
    cr, sr = math.cos(r * 0.5), math.sin(r * 0.5)
    cp, sp = math.cos(p * 0.5), math.sin(p * 0.5)
    cy, sy = math.cos(y * 0.5), math.sin(y * 0.5)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


class ImuSimStats:
    __slots__ = ("acks_sent", "backlog_frames", "bytes_sent", "commands", "corrupted", "dropped",
                 "duplicated", "foreign_sent", "generated", "heartbeats", "ignored_commands", "reordered",
                 "sent", "timesyncs")

    def __init__(self) -> None:
        self.generated = 0     # frames sampled
        self.sent = 0          # frames written to the transport
        self.dropped = 0       # dropout / seq-gap faults
        self.corrupted = 0     # bad-CRC fault
        self.bytes_sent = 0
        self.commands = 0      # COMMAND_LONGs handled
        self.acks_sent = 0
        self.heartbeats = 0
        self.foreign_sent = 0  # frames of the second system
        self.duplicated = 0
        self.reordered = 0
        self.ignored_commands = 0
        self.timesyncs = 0     # TIMESYNC requests answered
        self.backlog_frames = 0  # frames of the start-up backlog

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}


class ImuSimulator:
    """A MAVLink autopilot streaming attitude/IMU from a given truth (see module docstring)."""

    def __init__(self, transport: MavlinkTransport, cfg: ImuSimConfig | None = None) -> None:
        self.cfg = cfg = cfg if cfg is not None else ImuSimConfig()
        self.transport = transport
        key = parse_signing_key(cfg.signing_key_hex)
        self.codec = MavlinkCodec(cfg.system_id, cfg.component_id, key, cfg.signing_timestamp)
        self.signed = key is not None
        seeds = np.random.SeedSequence(cfg.seed).spawn(3)
        self.rng = np.random.default_rng(seeds[0])
        self.fault_rng = np.random.default_rng(seeds[1])
        self.wire_rng = np.random.default_rng(seeds[2])    # duplicates / reordering
        self.drift = 1.0 + cfg.clock_drift_ppm * 1e-6
        self.foreign: MavlinkCodec | None = (MavlinkCodec(cfg.foreign_system, cfg.foreign_component)
                                             if cfg.foreign_system else None)
        self._next_heartbeat_ns: int | None = None
        self._held: bytes | None = None                     # reorder: waits for the next datagram
        self.faults: list[ImuFault] = list(cfg.faults)
        self.default_rates_hz = {MSG_ATTITUDE: cfg.attitude_rate_hz,
                                 MSG_ATTITUDE_QUATERNION: cfg.quaternion_rate_hz,
                                 MSG_HIGHRES_IMU: cfg.highres_rate_hz}
        self.rates_hz: dict[int, float] = dict(self.default_rates_hz)
        self._next_due_ns: dict[int, int | None] = dict.fromkeys(STREAM_IDS)
        self._queue: deque[tuple[int, bytes]] = deque()
        self.stats = ImuSimStats()
        self.latency_ns = round(cfg.latency_s * 1e9)
        self.now_ns = cfg.boot_ns
        self.wire_clock_offset_ns = 0     # the firmware's clock − this simulator's (TIMESYNC ts1)
        self._pending_rates: list[tuple[int, int, float]] = []   # (apply at, msg id, rate): late honouring
        self._backlog_done = cfg.backlog_s <= 0.0
        self._normals: list[float] = []       # standard normals drawn ahead from rng (_noise3)
        self._normal_i = 0

    @classmethod
    def over_udp(cls, url: str, cfg: ImuSimConfig | None = None) -> ImuSimulator:
        """Real-time mode: a simulator sending to ``url`` (e.g. ``udpout:127.0.0.1:14550``), opened."""
        sim_cfg = cfg if cfg is not None else ImuSimConfig()
        transport = PymavlinkTransport(url, source_system=sim_cfg.system_id,
                                       source_component=sim_cfg.component_id)
        transport.open()
        return cls(transport, sim_cfg)

    # ---- configuration ----------------------------------------------------------------------
    def set_rate(self, msg_id: int, rate_hz: float) -> None:
        """Change a stream's rate (0 = off); the next sample is due one new period from now."""
        if msg_id not in self.rates_hz:
            raise ValueError(f"imu sim: no stream for message id {msg_id} (have {sorted(self.rates_hz)})")
        if not (rate_hz >= 0.0 and math.isfinite(rate_hz)):
            raise ValueError(f"imu sim: rate_hz must be finite and >= 0, got {rate_hz}")
        self.rates_hz[msg_id] = rate_hz
        self._next_due_ns[msg_id] = None

    def _fault(self, kind: ImuFaultKind, t_s: float) -> ImuFault | None:
        for f in self.faults:
            if f.kind == kind and f.active(t_s):
                return f
        return None

    # ---- lockstep ---------------------------------------------------------------------------
    def tick(self, now_ns: int, attitude_rad: Sequence[float], rates_rad_s: Sequence[float],
             specific_force_m_s2: Sequence[float]) -> int:
        """Handle commands, sample due streams, deliver visible frames; return frames written."""
        self.now_ns = now_ns
        self._handle_input(now_ns)
        if self._pending_rates:
            ready = [p for p in self._pending_rates if p[0] <= now_ns]
            if ready:
                self._pending_rates = [p for p in self._pending_rates if p[0] > now_ns]
                for _t, mid, rate in ready:
                    self.set_rate(mid, rate)
        if not self._backlog_done:
            self._backlog_done = True
            self._write_backlog(now_ns, attitude_rad, rates_rad_s, specific_force_m_s2)
        t_s = now_ns * 1e-9
        if self.signed:
            cfg = self.cfg
            self.codec.advance_signing_time(cfg.signing_timestamp + (now_ns - cfg.boot_ns) // 10_000)
        for msg_id in STREAM_IDS:
            rate = self.rates_hz[msg_id]
            if rate <= 0.0:
                continue
            period_ns = round(1e9 / (rate * self.drift))
            due = self._next_due_ns[msg_id]
            if due is None or due < now_ns - period_ns:
                due = now_ns                      # (re)start, or skip samples missed in a pause
            while due <= now_ns:
                self._sample(msg_id, due, t_s, attitude_rad, rates_rad_s, specific_force_m_s2)
                due += period_ns
            self._next_due_ns[msg_id] = due
        if self.cfg.heartbeat_rate_hz > 0.0 and (self._next_heartbeat_ns is None
                                                 or now_ns >= self._next_heartbeat_ns):
            self._heartbeats(now_ns)
        garbage = self._fault(ImuFaultKind.GARBAGE, t_s)
        if garbage is not None and garbage.value >= 1.0:
            junk = self.fault_rng.integers(0, 256, int(garbage.value), dtype=np.uint8).tobytes()
            self.transport.write(junk)
            self.stats.bytes_sent += len(junk)
        return self._deliver(now_ns)

    def _write_backlog(self, now_ns: int, att: Sequence[float], rates: Sequence[float],
                       sf: Sequence[float]) -> None:
        """What the autopilot sent over the last backlog_s before now, at its current rates, in one chunk."""
        start = now_ns - round(self.cfg.backlog_s * 1e9)
        due: list[tuple[int, int]] = []
        for msg_id in STREAM_IDS:
            rate = self.rates_hz[msg_id]
            if rate > 0.0:
                due += [(t, msg_id) for t in range(start, now_ns, round(1e9 / (rate * self.drift)))]
        for t, msg_id in sorted(due):              # in time order: the sequence numbers follow it
            self._sample(msg_id, t, t * 1e-9, att, rates, sf)
        frames = list(self._queue)
        self._queue.clear()
        chunk = b"".join(d for _t, d in frames)
        self.stats.backlog_frames += len(frames)
        self.stats.sent += len(frames)
        self.stats.bytes_sent += len(chunk)
        self.transport.write(chunk)

    def _heartbeats(self, now_ns: int) -> None:
        cfg = self.cfg
        self._next_heartbeat_ns = now_ns + round(1e9 / cfg.heartbeat_rate_hz)
        hb = self.codec.mav.heartbeat_encode(cfg.mav_type, cfg.mav_autopilot, 0, 0,
                                             mavlink2.MAV_STATE_ACTIVE, 3)
        self._queue.append((now_ns + self.latency_ns, self.codec.encode(hb)))
        self.stats.heartbeats += 1
        f = self.foreign
        if f is not None:
            kind = ((cfg.mav_type, cfg.mav_autopilot) if cfg.foreign_is_autopilot
                    else (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID))
            hb = f.mav.heartbeat_encode(kind[0], kind[1], 0, 0, mavlink2.MAV_STATE_ACTIVE, 3)
            self._queue.append((now_ns + self.latency_ns, f.encode(hb)))
            self.stats.foreign_sent += 1

    def _deliver(self, now_ns: int) -> int:
        n = 0
        q = self._queue
        cfg = self.cfg
        wire = cfg.duplicate_prob > 0.0 or cfg.reorder_prob > 0.0
        while q and q[0][0] <= now_ns:
            data = q.popleft()[1]
            if wire:
                n += self._write_quirky(data)
                continue
            self._write(data)
            n += 1
        if self._held is not None and not q:      # nothing to swap with: do not hold it back longer
            held, self._held = self._held, None
            self._write(held)
            n += 1
        return n

    def _write(self, data: bytes) -> None:
        self.transport.write(data)
        self.stats.sent += 1                      # includes COMMAND_ACKs and HEARTBEATs
        self.stats.bytes_sent += len(data)

    def _write_quirky(self, data: bytes) -> int:
        """One datagram through a link that duplicates and reorders (UDP)."""
        cfg = self.cfg
        rng = self.wire_rng
        n = 0
        if self._held is None and rng.random() < cfg.reorder_prob:
            self._held = data                     # goes out after the next one
            return 0
        self._write(data)
        n += 1
        if rng.random() < cfg.duplicate_prob:
            self._write(data)
            self.stats.duplicated += 1
            n += 1
        if self._held is not None:
            held, self._held = self._held, None
            self._write(held)
            self.stats.reordered += 1
            n += 1
        return n

    def next_visible_ns(self) -> int:
        """When the firmware can next see a frame from this simulator: the queued frame's visible
        time, else the next due sample's (+ latency); a large number when nothing is scheduled.
        (A lockstep clock jumps there: ``SimClock.next_event``.)"""
        t = self._queue[0][0] if self._queue else NEVER_NS
        for msg_id in STREAM_IDS:
            if self.rates_hz[msg_id] <= 0.0:
                continue
            due = self._next_due_ns[msg_id]
            v = (self.now_ns if due is None else due) + self.latency_ns
            if v < t:
                t = v
        return t

    def pending(self) -> int:
        """Frames sampled but not yet visible (latency)."""
        return len(self._queue)

    def _noise3(self, sigma: float) -> tuple[float, float, float]:
        """σ · (3 standard normals), the next three of ``rng.normal(0, 1, ·)``: drawn in blocks of
        :data:`NOISE_BLOCK` (numpy's Generator gives the same sequence for one call of 3k values as
        for k calls of 3, and each σ·z is the same double product), without a numpy call per sample."""
        buf = self._normals
        i = self._normal_i
        if i + 3 > len(buf):
            buf = self._normals = self.rng.normal(0.0, 1.0, NOISE_BLOCK).tolist()
            i = 0
        self._normal_i = i + 3
        return (buf[i] * sigma, buf[i + 1] * sigma, buf[i + 2] * sigma)

    def _sample(self, msg_id: int, t_ns: int, t_s: float, att: Sequence[float], rates: Sequence[float],
                sf: Sequence[float]) -> None:
        cfg = self.cfg
        boot_ns = t_ns - cfg.boot_ns
        if boot_ns < 0:
            boot_ns = 0
        if self.drift != 1.0:
            boot_ns = round(boot_ns * self.drift)
        mav = self.codec.mav
        rb = cfg.rate_bias_rad_s
        nr = self._noise3(cfg.rate_noise_rad_s) if cfg.rate_noise_rad_s > 0.0 else (0.0, 0.0, 0.0)
        wx, wy, wz = (float(rates[0] + rb[0] + nr[0]), float(rates[1] + rb[1] + nr[1]),
                      float(rates[2] + rb[2] + nr[2]))
        nan = self._fault(ImuFaultKind.NAN, t_s) is not None
        if msg_id == MSG_HIGHRES_IMU:
            ab = cfg.accel_bias_m_s2
            na = self._noise3(cfg.accel_noise_m_s2) if cfg.accel_noise_m_s2 > 0.0 else (0.0, 0.0, 0.0)
            # encode_values: pymavlink's bytes without its message object (lockstep runs this at 1 kHz)
            data = self.codec.encode_values(_HIGHRES, (
                boot_ns // 1000, float(sf[0] + ab[0] + na[0]), float(sf[1] + ab[1] + na[1]),
                float(sf[2] + ab[2] + na[2]), wx, wy, wz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 20.0,
                HIGHRES_FIELDS_ACC_GYRO, 0))
        else:
            na = self._noise3(cfg.attitude_noise_rad) if cfg.attitude_noise_rad > 0.0 else (0.0, 0.0, 0.0)
            r, p, y = float(att[0] + na[0]), float(att[1] + na[1]), float(att[2] + na[2])
            tb = (boot_ns // 1_000_000) & 0xFFFFFFFF
            if msg_id == MSG_ATTITUDE:
                if nan:
                    r = p = y = math.nan
                data = self.codec.encode_values(_ATTITUDE, (tb, r, p, y, wx, wy, wz))
                f = self.foreign
                if f is not None:
                    m = -1.0 if cfg.foreign_mirror else 1.0
                    other = f.encode_values(_ATTITUDE, (tb, m * r, m * p, m * y, m * wx, m * wy, m * wz))
                    self._queue.append((t_ns + self.latency_ns, other))
                    self.stats.foreign_sent += 1
            else:
                qw, qx, qy, qz = euler_to_quaternion(r, p, y)
                if nan:
                    qw = qx = qy = qz = math.nan
                data = self.codec.encode(mav.attitude_quaternion_encode(tb, qw, qx, qy, qz, wx, wy, wz))
        self.stats.generated += 1
        if self._fault(ImuFaultKind.DROPOUT, t_s) is not None:
            self.stats.dropped += 1
            return
        gap = self._fault(ImuFaultKind.SEQ_GAP, t_s)
        if gap is not None and self.fault_rng.random() < gap.value:
            self.stats.dropped += 1
            return
        if self._fault(ImuFaultKind.BAD_CRC, t_s) is not None:
            buf = bytearray(data)
            i = len(buf) - 2 - (MAVLINK2_SIGNATURE_BYTES if buf[2] & MAVLINK_IFLAG_SIGNED else 0)
            buf[i] ^= 0xFF
            buf[i + 1] ^= 0x5A
            data = bytes(buf)
            self.stats.corrupted += 1
        spike = self._fault(ImuFaultKind.LATENCY_SPIKE, t_s)
        visible = t_ns + self.latency_ns + (round(spike.value * 1e9) if spike is not None else 0)
        self._queue.append((visible, data))

    # ---- commands from the firmware ---------------------------------------------------------
    def _handle_input(self, now_ns: int) -> None:
        codec = self.codec
        while True:
            data = self.transport.read()
            if not data:
                return
            msg = codec.feed(data)
            while msg is not None:
                mid = msg._header.msgId
                if mid == mavlink2.MAVLINK_MSG_ID_COMMAND_LONG:
                    self._on_command(msg)
                elif mid == mavlink2.MAVLINK_MSG_ID_TIMESYNC and self.cfg.answer_timesync and msg.tc1 == 0:
                    self._on_timesync(msg)
                msg = codec.next()

    def autopilot_clock_ns(self, t_ns: int) -> int:
        """The autopilot's own clock (ns since its boot, running fast by clock_drift_ppm) at sim time t."""
        boot = t_ns - self.cfg.boot_ns
        return round(boot * self.drift) if boot > 0 else 0

    def _on_timesync(self, msg: Any) -> None:
        now = self.now_ns
        visible = now
        for t, _d in self._queue:                 # delivered behind what is queued (sequence order)
            if t > visible:
                visible = t
        t_req = msg.ts1 - self.wire_clock_offset_ns
        t_stamp = (t_req + visible) // 2 if 0 <= now - t_req <= 1_000_000_000 else now
        reply = self.codec.mav.timesync_encode(self.autopilot_clock_ns(t_stamp), msg.ts1)
        self._queue.append((now, self.codec.encode(reply)))
        self.stats.timesyncs += 1

    def _on_command(self, msg: Any) -> None:
        cfg = self.cfg
        if msg.target_system not in (0, cfg.system_id) or msg.target_component not in (0, cfg.component_id):
            return
        self.stats.commands += 1
        if msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL and (
                cfg.ignore_message_interval or self.now_ns < round(cfg.interval_ignore_s * 1e9)):
            self.stats.ignored_commands += 1
            return
        result = mavlink2.MAV_RESULT_UNSUPPORTED
        if msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(msg.param1)
            interval_us = msg.param2
            if msg_id in self.rates_hz and math.isfinite(interval_us):
                if interval_us == 0.0:
                    rate = self.default_rates_hz[msg_id]
                elif interval_us < 0.0:
                    rate = 0.0
                else:
                    rate = 1e6 / interval_us
                if cfg.interval_apply_delay_s > 0.0:
                    self._pending_rates.append((self.now_ns + round(cfg.interval_apply_delay_s * 1e9),
                                                msg_id, rate))
                else:
                    self.set_rate(msg_id, rate)
                result = mavlink2.MAV_RESULT_ACCEPTED
            else:
                result = mavlink2.MAV_RESULT_DENIED
        h = msg._header
        ack = self.codec.mav.command_ack_encode(msg.command, result, 0, 0, h.srcSystem, h.srcComponent)
        # queued behind the frames already sampled: the link stays in sequence-number order
        self._queue.append((self.now_ns, self.codec.encode(ack)))
        self.stats.acks_sent += 1
