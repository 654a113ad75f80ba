"""Real-time simulator processes (plant + motor drivers, IMU) and a firmware process, for `agro bench`
(docs/design.md §12).

All three share CLOCK_MONOTONIC (system wide) and a run origin ``t_start_ns``; run time
t_run = monotonic − t_start. They talk only over the wire:

- CAN: python-can ``udp_multicast`` buses (one group per configured bus), opened with
  :func:`drivers.can_bus.open_bus` — only inside the private namespace (:mod:`hil.runners.netns`);
- MAVLink: UDP on 127.0.0.1 (firmware ``udpin:127.0.0.1:PORT``, the IMU sends to it).

plus a small shared array through which the plant publishes the truth the IMU samples
(:data:`TRUTH_FIELDS`) — the stand-in for the physics an IMU would feel.

Each child sends one result dict on its queue at the end. Frame accounting
(:class:`CountingBus`): each bus has its own group and UDP port, so a socket hears only its
bus, but it still receives its own frames (loopback), so per direction only frames of the other
side's command ids for nodes of that bus count: the firmware's host commands (sent by the
firmware, received by the plant) and the drivers' heartbeats / encoder estimates / errors
(sent by the plant, including flood frames on those ids, received by the firmware).
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import queue
import socket
import time
import traceback
from dataclasses import replace
from multiprocessing.sharedctypes import SynchronizedArray
from typing import Any

import can

from drivers import cansimple as cs
from drivers.bus_wrapper import ForwardingBus
from drivers.can_bus import open_bus
from drivers.mavlink_imu import MavlinkImu
from drivers.mavlink_link import MavlinkTransport
from firmware_py.assembly import build_firmware
from firmware_py.clock import MonotonicClock
from firmware_py.config import BusConfig, Config
from firmware_py.errors import AgroError
from firmware_py.telemetry import CycleRecord
from hil.robot.imu_sim import ImuSimulator
from hil.runners.rig import FaultyBus, MotorRig, fault_window_ns, imu_sim_config, rig_realtime
from hil.scenario import Scenario

TRUTH_FIELDS = 10            # t_run_ns, attitude[3], rates[3], specific force FRD[3]
IMU_PORT = 14550
GROUPS = ("239.74.163.2", "239.74.163.3", "239.74.163.4", "239.74.163.5")
# One UDP port per bus: python-can binds udp_multicast sockets to ("", port), so buses sharing
# a port would hear each other's groups (Linux IP_MULTICAST_ALL); `agro check-config` rejects that.
FIRST_PORT = 43114
HOST_CMDS = frozenset(int(c) for c in (cs.Cmd.ESTOP, cs.Cmd.SET_AXIS_STATE, cs.Cmd.SET_CONTROLLER_MODE,
                                       cs.Cmd.SET_INPUT_TORQUE, cs.Cmd.CLEAR_ERRORS))
DEVICE_CMDS = frozenset(int(c) for c in (cs.Cmd.HEARTBEAT, cs.Cmd.GET_ENCODER_ESTIMATES, cs.Cmd.GET_ERROR))


def run_children(procs: list[Any], out: Any, timeout_s: float, what: str) -> dict[str, dict[str, Any]]:
    """Start the firmware, plant and IMU processes, collect each one's result dict from ``out``
    (keyed by its "role"), join them (terminating stragglers) and raise :class:`AgroError`
    naming every child that reported an error or sent no result."""
    for p in procs:
        p.start()
    results: dict[str, dict[str, Any]] = {}
    deadline = time.monotonic() + timeout_s
    try:
        while len(results) < len(procs) and time.monotonic() < deadline:
            try:
                r = out.get(timeout=1.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs) and out.empty():
                    break
                continue
            results[r["role"]] = r
    finally:
        for p in procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()
                p.join(timeout=2.0)
    errors = [f"{role}: {r['error'].strip().splitlines()[-1]}" for role, r in results.items() if "error" in r]
    missing = {"firmware", "plant", "imu"} - set(results)
    if errors or missing:
        detail = "; ".join(errors + [f"{m}: no result (crashed or timed out)" for m in sorted(missing)])
        raise AgroError(f"{what} failed: {detail}")
    return results


def realtime_config(cfg: Config, imu_port: int = IMU_PORT) -> Config:
    """The firmware's config for real-time HIL: buses on udp_multicast groups, IMU on 127.0.0.1."""
    buses = tuple(BusConfig(b.name, f"udp_multicast:{GROUPS[i]}:{FIRST_PORT + i}", b.bitrate)
                  for i, b in enumerate(cfg.can.buses))
    return replace(cfg, can=replace(cfg.can, buses=buses),
                   imu=replace(cfg.imu, url=f"udpin:127.0.0.1:{imu_port}"))


def _node_bus(cfg: Config) -> dict[int, str]:
    return {m.node_id: m.bus for m in cfg.motors}


class CountingBus(ForwardingBus):
    """Counts the frames of one direction on this bus: sent with a command id in ``to_cmds``,
    received with one in ``from_cmds`` — both only for node ids configured on this bus."""

    def __init__(self, bus: can.BusABC, name: str, node_bus: dict[int, str],
                 from_cmds: frozenset[int], to_cmds: frozenset[int]) -> None:
        super().__init__(bus, f"counting({name})")
        self.name = name
        self._node_bus = node_bus
        self._from = from_cmds
        self._to = to_cmds
        self.counting = True
        self.sent = 0
        self.own_echo = 0
        self._received = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        if self.counting:
            if self._mine(msg, self._to):
                self.sent += 1
            elif self._mine(msg, self._from):
                self.own_echo += 1    # comes back to this socket (multicast loopback): not received

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._bus.recv(timeout)
        if msg is not None and self.counting and self._mine(msg, self._from):
            self._received += 1
        return msg

    @property
    def received(self) -> int:
        return self._received - self.own_echo

    def _mine(self, msg: can.Message, cmds: frozenset[int]) -> bool:
        return (not msg.is_extended_id and not msg.is_error_frame
                and self._node_bus.get(msg.arbitration_id >> cs.CMD_BITS) == self.name
                and (msg.arbitration_id & cs.CMD_MASK) in cmds)


class UdpSimEnd(MavlinkTransport):
    """The autopilot's end of the MAVLink UDP link: sends to 127.0.0.1:port, reads the replies."""

    def __init__(self, port: int) -> None:
        self.addr = ("127.0.0.1", port)
        self.sock: socket.socket | None = None
        self.send_errors = 0

    def open(self) -> None:
        if self.sock is None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            self.sock = s

    def read(self) -> bytes:
        assert self.sock is not None
        try:
            return self.sock.recv(65536)
        except (BlockingIOError, ConnectionRefusedError):
            return b""

    def write(self, data: bytes) -> None:
        assert self.sock is not None
        try:
            self.sock.sendto(data, self.addr)
        except OSError:   # nobody listening yet (ICMP port unreachable): the frame is lost
            self.send_errors += 1

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class StateRecorder:
    """The firmware's Recorder: keeps state/torque per cycle and the torque frames sent (no files)."""

    def __init__(self, t_start_ns: int) -> None:
        self.t0 = t_start_ns
        self.t_ns: list[int] = []
        self.state: list[int] = []
        self.body: list[tuple[float, float, float]] = []
        self.imu_age_ns: list[int] = []
        self.torque_frames: list[tuple[int, str, int, bytes]] = []
        self.counting = True

    def can_frame(self, t_ns: int, bus: str, arbitration_id: int, data: bytes, is_rx: bool) -> None:
        if not is_rx and self.counting and arbitration_id & cs.CMD_MASK == cs.Cmd.SET_INPUT_TORQUE:
            self.torque_frames.append((t_ns - self.t0, bus, arbitration_id, bytes(data)))

    def mavlink(self, t_ns: int, raw: bytes) -> None:
        return None

    def cycle(self, rec: CycleRecord) -> None:
        self.t_ns.append(rec.t_ns - self.t0)
        self.state.append(rec.state)
        self.body.append((rec.body_cmd_nm[0], rec.body_cmd_nm[1], rec.body_cmd_nm[2]))
        self.imu_age_ns.append(rec.imu_age_ns)

    def close(self) -> None:
        return None


def _sleep_until(t_ns: int) -> None:
    MonotonicClock(200).sleep_until(t_ns)


def _quiet_gc() -> None:
    """No collector pauses in a simulator process during the flight: a generation-2 collection
    of this process's start-up objects stalled the IMU stream by ~13 ms (> imu.max_age_ms) at a
    repeatable ~1.66 s into every run, which the firmware rightly reported as a stale IMU. The
    children run for seconds, so what cyclic garbage they make simply waits for the exit."""
    gc.collect()
    gc.freeze()
    gc.disable()


def _rt_priority(priority: int) -> None:
    """SCHED_FIFO for the firmware process when permitted (as `agro run` asks); ignore refusal."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


# -------------------------------------------------------------------- firmware ---
def firmware_main(cfg: Config, sc: Scenario, law: str, t_start_ns: int, duration_s: float, seed: int,
                  barrier: Any, done: Any, out: Any) -> None:
    """The unchanged firmware (build_firmware + Firmware.run on CLOCK_MONOTONIC), as `agro run` flies it."""
    try:
        nb = _node_bus(cfg)
        raw = {b.name: open_bus(b.uri, b.bitrate) for b in cfg.can.buses}
        counting = {n: CountingBus(b, n, nb, DEVICE_CMDS, HOST_CMDS) for n, b in raw.items()}
        faulty = {n: FaultyBus(b, n, seed * 1009 + i) for i, (n, b) in enumerate(counting.items())}
        clock = MonotonicClock(cfg.loop.spin_us)
        rec = StateRecorder(t_start_ns)
        imu = MavlinkImu(cfg.imu)
        fw = build_firmware(cfg, clock, buses=faulty, imu=imu, recorder=rec, law=law, telemetry_thread=False)
        fw.arm()
        _rt_priority(cfg.loop.sched_priority)
        barrier.wait(timeout=30)
        _sleep_until(t_start_ns)
        fw.start()
        period = round(1e9 / cfg.control.rate_hz)
        n = math.ceil(duration_s * 1e9 / period)
        bus_faults = [(f, *fault_window_ns(sc, f)) for f in sc.faults if f.kind in ("can_drop", "bus_off")]
        if bus_faults:
            # Bus faults switch on between cycles: run in slices of 1 ms.
            for _k in range(n):
                t = clock.now_ns() - t_start_ns
                for f, start, end in bus_faults:
                    for name, b in faulty.items():
                        if f.bus in ("all", name):
                            if f.kind == "bus_off" and t >= start:
                                b.go_bus_off()
                            elif f.kind == "can_drop":
                                b.drop_probability = f.probability if start <= t < end else 0.0
                fw.step()
                clock.sleep_until(t_start_ns + (_k + 1) * period)
        else:
            fw.run(max_cycles=n)
        for cb in counting.values():
            cb.counting = False
        rec.counting = False
        done.set()
        stats = fw.stats.summary()
        time.sleep(0.005)     # the plant stops counting before the shutdown frames arrive
        fw.shutdown()
        for b in faulty.values():
            b.shutdown()
        out.put({"role": "firmware", "t_ns": rec.t_ns, "state": rec.state, "body": rec.body,
                 "torque_frames": rec.torque_frames, "imu_age_ns": rec.imu_age_ns,
                 "fault_reason": fw.sm.fault_reason,
                 "overruns": fw.stats.overruns, "stats": stats,
                 "sent": {n: b.sent for n, b in counting.items()},
                 "received": {n: b.received for n, b in counting.items()},
                 "lost_injected": sum(b.dropped_tx + b.dropped_rx + b.refused_tx for b in faulty.values()),
                 "imu": imu.stats.as_dict()})
    except BaseException:
        done.set()
        out.put({"role": "firmware", "error": traceback.format_exc()})


# ------------------------------------------------------------ drivers + plant ---
def _publish(truth: SynchronizedArray, t_ns: int, state: list[float], sf: tuple[float, float, float]) -> None:
    with truth.get_lock():
        truth[0] = float(t_ns)
        truth[1:4] = state[0:3]
        truth[4:7] = state[3:6]
        truth[7:10] = sf


def plant_main(cfg: Config, sc: Scenario, t_start_ns: int, duration_s: float, seed: int,
               truth: SynchronizedArray, barrier: Any, fw_done: Any, out: Any) -> None:
    """Simulated ODrives on udp_multicast + the robot, at 1 kHz on absolute deadlines."""
    try:
        nb = _node_bus(cfg)
        buses = {b.name: CountingBus(open_bus(b.uri, b.bitrate), b.name, nb, HOST_CMDS,
                                     DEVICE_CMDS) for b in cfg.can.buses}
        rig = MotorRig(cfg, sc, dict(buses), dict(buses), seed=seed)
        r = rig.robot
        period = round(1e9 / cfg.control.rate_hz)
        series: dict[str, list[Any]] = {"t_ns": [], "att": [], "rates": [], "applied": [], "wheels": [],
                                        "delta": []}
        clock = MonotonicClock(0)
        # the ODrives are real-time hardware: SCHED_FIFO below the firmware, memory locked
        rt = rig_realtime(cfg.loop.sim_sched_priority, cfg.loop.sched_priority)
        _publish(truth, 0, r.state, r.specific_force_frd_m_s2(0.0))
        _quiet_gc()
        barrier.wait(timeout=30)
        n = math.ceil(duration_s * 1e9 / period)
        late = 0
        k_stop: int | None = None        # set once the firmware is done
        k = -1
        while k_stop is None or k < k_stop:
            k += 1
            if k_stop is None and fw_done.is_set():
                k_stop = k + 200       # 200 ms more: the firmware's last frames, then stop
            if k > 20 * n + 60_000:
                raise TimeoutError("plant: the firmware process never finished")
            t_k = k * period
            clock.sleep_until(t_start_ns + t_k)
            if clock.now_ns() - t_start_ns - t_k > period:
                late += 1
            if k > 0:
                r.advance(period * 1e-9)        # ZOH: the torque taken at the previous tick
            rig.set_feedback()
            rig.take_setpoints(t_k)
            _publish(truth, t_k, r.state, r.specific_force_frd_m_s2(t_k * 1e-9))
            if fw_done.is_set():   # after draining the last cycle's frames, before the shutdown ones
                for b in buses.values():
                    b.counting = False
            if k <= n:
                series["t_ns"].append(t_k)
                series["att"].append((r.state[0], r.state[1], r.state[2]))
                series["rates"].append((r.state[3], r.state[4], r.state[5]))
                series["applied"].append(tuple(rig.applied_nm))
                series["wheels"].append(tuple(r.wheel_speed_rad_s()))
                series["delta"].append(tuple(r.delta_rad))
        for b in buses.values():
            b.shutdown()
        out.put({"role": "plant", **series, "late_ticks": late, "rt": rt.as_dict(),
                 "attitude_at_impact_rad": r.attitude_at_impact_rad,
                 "sent": {n_: b.sent for n_, b in buses.items()},
                 "received": {n_: b.received for n_, b in buses.items()},
                 "flood_frames": rig.flood_sent,
                 "odrive_rx_garbage": sum(s.rx_garbage for s in rig.sims.values())})
    except BaseException:
        out.put({"role": "plant", "error": traceback.format_exc()})


# ------------------------------------------------------------------------- IMU ---
def imu_main(cfg: Config, sc: Scenario, t_start_ns: int, duration_s: float, seed: int,
             truth: SynchronizedArray, port: int, barrier: Any, fw_done: Any, out: Any) -> None:
    """The MAVLink autopilot: samples the published truth, streams over UDP to the firmware."""
    try:
        link = UdpSimEnd(port)
        link.open()
        sim = ImuSimulator(link, imu_sim_config(sc, seed))
        clock = MonotonicClock(0)
        rt = rig_realtime(cfg.loop.sim_sched_priority, cfg.loop.sched_priority)     # so is the autopilot
        _quiet_gc()
        barrier.wait(timeout=30)
        period = round(1e9 / cfg.imu.attitude_rate_hz)
        att = [0.0, 0.0, 0.0]
        rates = [0.0, 0.0, 0.0]
        sf = [0.0, 0.0, 0.0]
        k = -1
        k_stop: int | None = None
        while k_stop is None or k < k_stop:
            k += 1
            if k_stop is None and fw_done.is_set():
                k_stop = k + 100
            t_k = k * period
            clock.sleep_until(t_start_ns + t_k)
            with truth.get_lock():
                att[:] = truth[1:4]
                rates[:] = truth[4:7]
                sf[:] = truth[7:10]
            sim.tick(max(t_k, 0), att, rates, sf)
        link.close()
        out.put({"role": "imu", "stats": sim.stats.as_dict(), "send_errors": link.send_errors,
                 "rt": rt.as_dict()})
    except BaseException:
        out.put({"role": "imu", "error": traceback.format_exc()})

