"""IMU → CAN latency of the real firmware loop, free-running grid vs IMU-triggered (docs/design.md §7).

:func:`measure_imu_to_can` runs, in real time on this machine:

- an IMU process (forked) that streams MAVLink2 HIGHRES_IMU then ATTITUDE as UDP datagrams to
  127.0.0.1 at ``imu_rate_hz`` on absolute deadlines (its own phase, unrelated to the loop's),
  ATTITUDE ``time_boot_ms`` = sample index n; it records CLOCK_MONOTONIC just before each
  ATTITUDE ``sendto`` (t_send[n]);
- in this process, the firmware as ``agro run`` builds it (:func:`firmware_py.assembly.build_firmware`:
  real :class:`~drivers.odrive.OdriveDriver` on python-can ``virtual`` buses, real
  :class:`~drivers.mavlink_imu.MavlinkImu` on ``udpin:127.0.0.1:PORT``, :class:`MonotonicClock`)
  with ``[loop] imu_trigger`` off or on. The simulated ODrives (:class:`hil.runners.rig.MotorRig` on
  :class:`hil.runners.rig.SimPort`) answer from the firmware thread when a driver polls — i.e. after
  the cycle's torque frames have left, so they never sit between a sample and its frames.

Latency of sample n = t(Set_Input_Torque frame sent in the first step that read sample n) −
t_send[n]; "first" is the cycle's first torque frame, "last" its eighth (all actuators
commanded). CLOCK_MONOTONIC is system wide, so the two processes' stamps compare directly.
Both sides get SCHED_FIFO and their own CPU when permitted. A benchmark, never a test.
"""

from __future__ import annotations

import gc
import math
import multiprocessing as mp
import os
import socket
import threading
import time
from array import array
from dataclasses import replace
from typing import Any

import can
import numpy as np

from drivers import cansimple as cs
from drivers.mavlink_imu import MavlinkImu
from drivers.mavlink_link import MavlinkCodec
from firmware_py.assembly import build_firmware
from firmware_py.clock import MonotonicClock
from firmware_py.config import BusConfig, Config
from firmware_py.rt import apply_realtime
from firmware_py.state_machine import State
from hil.runners.lockstep import unique_channel
from hil.runners.rig import MotorRig, SimPort
from hil.scenario import load_scenario

G_M_S2 = 9.80665


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _imu_sender(port: int, n: int, rate_hz: float, t0_ns: int, cpu: int, prio: int, out: Any,
                drift_ppm: float = 0.0) -> None:
    """Child: n samples at rate_hz from t0 (absolute deadlines), stamps of every ATTITUDE send. The
    autopilot's clock runs fast by ``drift_ppm``: its period on this clock is 1 / (rate·(1 + ppm·10⁻⁶))."""
    with_rt = []
    try:
        os.sched_setaffinity(0, {cpu})
        with_rt.append("cpu")
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        with_rt.append("fifo")
    except (OSError, AttributeError):
        pass
    codec = MavlinkCodec(1, 1)
    mav = codec.mav
    att, hri = [], []
    for k in range(n):
        hri.append(codec.encode(mav.highres_imu_encode(k * 1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                       0.0, 0.0, 0.0, 20.0, 0b111)))
        # a constant tilt, so the law commands torque (free fall → AIRBORNE)
        att.append(codec.encode(mav.attitude_encode(k, math.radians(10.0), math.radians(-5.0), 0.0,
                                                    0.0, 0.0, 0.0)))
    sent = array("q", [0]) * n
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dst = ("127.0.0.1", port)
    clock = MonotonicClock(spin_us=100)
    period = 1e9 / (rate_hz * (1.0 + drift_ppm * 1e-6))
    mono = time.monotonic_ns
    for k in range(n):
        clock.sleep_until(t0_ns + round(k * period))
        sock.sendto(hri[k], dst)
        sent[k] = mono()
        sock.sendto(att[k], dst)
    sock.close()
    out.put({"sent_ns": sent.tobytes(), "rt": with_rt})


class _StampBus(can.BusABC):
    """The firmware's bus, stamping every Set_Input_Torque send with (t, ATTITUDE time_boot_ms of
    the sample the step read); on the first empty receive after sending, the simulated ODrives run."""

    def __init__(self, bus: can.BusABC, fw_box: list[Any], rig_box: list[MotorRig], stamps: array[int],
                 flags: list[bool]) -> None:
        self._bus = bus
        self.channel_info = "stamp"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False
        self._fw = fw_box
        self._rig = rig_box
        self._stamps = stamps
        self._flags = flags          # [0]: frames sent since the simulators last ran

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        if msg.arbitration_id & cs.CMD_MASK == cs.Cmd.SET_INPUT_TORQUE and self._fw:
            st = self._stamps
            st.append(time.monotonic_ns())
            st.append(self._fw[0].sample.attitude_boot_ms)
        self._flags[0] = True

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._bus.recv(timeout)
        if msg is None and self._flags[0] and self._rig:
            self._flags[0] = False
            rig = self._rig[0]
            now = time.monotonic_ns()
            rig.take_setpoints(now)
            rig.set_feedback()
            msg = self._bus.recv(timeout)
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        if not self._is_shutdown:
            self._is_shutdown = True
            self._bus.shutdown()


def measure_imu_to_can(cfg: Config, *, imu_trigger: bool, seconds: float = 10.0, imu_rate_hz: float = 1000.0,
                       blocking_wait: bool = True, controller: str = "abs", warmup_s: float = 0.5,
                       realtime: bool = True, spin_us: int | None = None,
                       drift_ppm: float = 0.0) -> dict[str, Any]:
    """IMU → CAN latency (µs, p50/p99/max, first and last torque frame of the step) and loop
    counters for one real-time run. ``blocking_wait`` False hides ``MavlinkImu.wait_input`` so
    the triggered loop spin-polls instead of blocking; ``spin_us`` overrides ``loop.spin_us`` (the grid
    clock's final spin, and the triggered loop's spin window around the expected sample); ``drift_ppm``:
    the sender's clock drift against ours. ``doubled_samples``: steps that used the same sample as
    the step before; ``skipped_samples``: samples in the window that no step used."""
    port = free_udp_port()
    tag = unique_channel("agro-lat")
    buses = tuple(BusConfig(b.name, f"virtual:{tag}-{b.name}", b.bitrate) for b in cfg.can.buses)
    c = replace(cfg, can=replace(cfg.can, buses=buses), imu=replace(cfg.imu, url=f"udpin:127.0.0.1:{port}"),
                loop=replace(cfg.loop, imu_trigger=imu_trigger,
                             spin_us=cfg.loop.spin_us if spin_us is None else spin_us),
                state_machine=replace(cfg.state_machine, airborne_timeout_s=max(60.0, 2 * seconds)))
    # a 5 ms hiccup of this shared machine would fault the run (zero torque, a cheaper step): allow 50 ms
    c = replace(c, imu=replace(c.imu, max_age_ms=50.0))
    n_samples = round((seconds + warmup_s + 1.5) * imu_rate_hz)
    channels = {b.name: f"{tag}-{b.name}" for b in cfg.can.buses}
    fw_raw = {n: can.Bus(interface="virtual", channel=ch) for n, ch in channels.items()}
    ports = {n: SimPort(ch, n) for n, ch in channels.items()}
    fw_box: list[Any] = []
    rig_box: list[MotorRig] = []
    stamps: array[int] = array("q")
    flags = [False]
    fw_buses = {n: _StampBus(b, fw_box, rig_box, stamps, flags) for n, b in fw_raw.items()}
    rig = MotorRig(c, load_scenario("paper"), ports)
    rig_box.append(rig)
    imu = MavlinkImu(c.imu)
    if not blocking_wait:
        imu._wait = None        # wait_input then returns at once: the loop spin-polls instead
    clock = MonotonicClock(c.loop.spin_us)
    fw = build_firmware(c, clock, buses=fw_buses, imu=imu, law=controller, telemetry_thread=False,
                        manage_gc=True)          # as `agro run`: gc frozen, off in flight
    fw_box.append(fw)

    ctx = mp.get_context("fork")
    out: Any = ctx.Queue()
    ncpu = os.cpu_count() or 1
    t0 = time.monotonic_ns() + 300_000_000
    sender = ctx.Process(target=_imu_sender, args=(port, n_samples, imu_rate_hz, t0, 0, 70, out, drift_ppm),
                         name="agro-lat-imu")
    sender.start()
    rt_rep = apply_realtime(replace(c.loop, cpu_affinity=(1,) if ncpu > 1 else ()), lock_memory=False) \
        if realtime else None
    fifo = rt_rep.sched_fifo_priority if rt_rep is not None else 0
    try:
        gc.collect()            # so the collect in fw.start() is short (driver start-up timeout: 50 ms)
        fw.start()
        fw.arm()
        fw.run(stop=_Deadline(t0 + round((seconds + warmup_s) * 1e9)))
        state = fw.state
        fault = (f"{fw.sm.fault_reason} at t = {(fw.sm.entered_ns - t0) / 1e9:.3f} s of the stream"
                 if state is State.FAULT else "")
        res = out.get(timeout=30.0)
    finally:
        fw.shutdown()
        if rt_rep is not None:
            rt_rep.restore()
        sender.join(timeout=10.0)
        for p in ports.values():
            p.shutdown()
        for b in fw_buses.values():
            b.shutdown()
    sent = np.frombuffer(res["sent_ns"], dtype=np.int64)
    st = np.asarray(stamps, dtype=np.int64).reshape(-1, 2)
    t_from = t0 + round(warmup_s * 1e9)
    first_lat, last_lat = [], []
    doubled = 0
    used: set[int] = set()
    i, m = 0, len(st)
    while i < m:
        t, n = st[i]
        j = i
        while j + 1 < m and st[j + 1, 1] == n and j - i < 7:
            j += 1
        if 0 <= n < len(sent) and sent[n] >= t_from and sent[n] > 0:
            if i == 0 or st[i - 1, 1] != n:
                first_lat.append(t - sent[n])
                last_lat.append(st[j, 0] - sent[n])
                used.add(int(n))
            else:
                doubled += 1
        i = j + 1
    skipped = 0
    if used:
        lo, hi = min(used), max(used)
        skipped = (hi - lo + 1) - len(used)
    stats = fw.stats.summary()

    def pct(v: list[int]) -> dict[str, float]:
        a = np.asarray(v, dtype=np.float64) / 1e3
        if a.size == 0:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
        return {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1),
                "max": round(float(a.max()), 1), "n": int(a.size)}

    n_window = int(np.sum(sent >= t_from))
    return {
        "imu_trigger": imu_trigger,
        "spin_us": c.loop.spin_us,
        "blocking_wait": blocking_wait and imu_trigger,
        "state": State(state).name,
        "fault_reason": fault,
        "first_frame_us": pct(first_lat),
        "last_frame_us": pct(last_lat),
        "samples_in_window": n_window,
        "samples_used": len(first_lat),
        "doubled_samples": doubled,
        "skipped_samples": skipped,
        "drift_ppm": drift_ppm,
        "watchdog_steps": fw.watchdog_steps,
        "cycles": fw.cycle,
        "overruns": fw.stats.overruns,
        "loop": stats,
        "sender_rt": res["rt"],
        "firmware_rt": f"fifo {fifo}" if fifo else "no fifo",
    }


class _Deadline(threading.Event):
    """A ``stop`` event that is set from a CLOCK_MONOTONIC time on (checked once a cycle)."""

    def __init__(self, t_ns: int) -> None:
        super().__init__()
        self.t_ns = t_ns

    def is_set(self) -> bool:
        return time.monotonic_ns() >= self.t_ns


def main() -> None:  # pragma: no cover - manual benchmark
    import argparse
    import json

    from firmware_py.config import load_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--modes", default="grid,trigger,trigger-spin")
    ap.add_argument("--imu-rate-hz", type=float, default=1000.0)
    ap.add_argument("--spin-us", type=int, default=None)
    a = ap.parse_args()
    cfg = load_config()
    for mode in a.modes.split(","):
        r = measure_imu_to_can(cfg, imu_trigger=mode != "grid", blocking_wait=mode == "trigger",
                               seconds=a.seconds, imu_rate_hz=a.imu_rate_hz, spin_us=a.spin_us)
        r.pop("loop")
        print(mode, json.dumps(r), flush=True)


if __name__ == "__main__":  # pragma: no cover
    main()
