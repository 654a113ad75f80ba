"""Real-time HIL: firmware, motor drivers + plant, and IMU as three processes (``--mode realtime``).

Runs only inside the private network namespace of :mod:`hil.netns` (CAN frames travel as
python-can ``udp_multicast`` datagrams on ``lo``; MAVLink as UDP on 127.0.0.1). The
processes (:mod:`hil.procs`) are forked from here, meet at a barrier after opening their
sockets, and start their 1 kHz absolute-deadline loops at a common CLOCK_MONOTONIC origin.

Frames sent / received / lost: over the firmware's flight window, firmware → plant and
plant → firmware (see :mod:`hil.procs` for how multicast echoes are excluded);
``frames_lost`` = frames sent by one side that the other never received, plus the frames a
scenario's fault dropped on purpose (``frames_lost_injected``). The same
:class:`~hil.lockstep.HilResult` evaluation as lockstep judges the outcome; settle times,
overruns and losses depend on the machine's load (reported, never asserted as timings).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import queue
import sys
import time
from typing import Any

import numpy as np

from firmware_py.commands.common import print_json
from firmware_py.config import Config
from firmware_py.control import make_law
from firmware_py.errors import AgroError
from hil.lockstep import FlightSeries, HilResult
from hil.netns import ensure_private_netns, in_private_netns
from hil.procs import IMU_PORT, TRUTH_FIELDS, firmware_main, imu_main, plant_main, realtime_config
from hil.scenario import Scenario

START_DELAY_S = 1.0


def run_realtime(cfg: Config, sc: Scenario, controller: str, *, seed: int = 0,
                 duration_s: float | None = None, imu_port: int = IMU_PORT) -> HilResult:
    """Fly one scenario in real time (must already be inside the private namespace)."""
    if not in_private_netns():
        raise AgroError("real-time HIL must run inside the private network namespace (hil.netns)")
    fw_cfg = realtime_config(sc.firmware_config(cfg), imu_port)
    law = make_law(controller, fw_cfg)
    duration = duration_s if duration_s is not None else sc.run_s
    ctx = mp.get_context("fork")
    truth = ctx.Array("d", TRUTH_FIELDS)
    barrier = ctx.Barrier(3)
    done = ctx.Event()
    out: Any = ctx.Queue()
    t_start = time.monotonic_ns() + round(START_DELAY_S * 1e9)
    procs = [
        ctx.Process(target=plant_main, name="agro-hil-plant",
                    args=(fw_cfg, sc, t_start, duration, seed, truth, barrier, done, out)),
        ctx.Process(target=imu_main, name="agro-hil-imu",
                    args=(fw_cfg, sc, t_start, duration, seed, truth, imu_port, barrier, done, out)),
        ctx.Process(target=firmware_main, name="agro-hil-firmware",
                    args=(fw_cfg, sc, controller, t_start, duration, seed, barrier, done, out)),
    ]
    wall0 = time.perf_counter()
    results = run_children(procs, out, duration + START_DELAY_S + 60.0, "real-time HIL")
    wall = time.perf_counter() - wall0 - START_DELAY_S
    return _result(fw_cfg, sc, controller, law.adaptive, results, wall, duration)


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


def _result(cfg: Config, sc: Scenario, controller: str, adaptive: bool, res: dict[str, dict[str, Any]],
            wall_s: float, duration_s: float) -> HilResult:
    fw, pl, imu = res["firmware"], res["plant"], res["imu"]
    ser = FlightSeries()
    ser.t_ns = list(pl["t_ns"])
    ser.attitude_rad = [tuple(a) for a in pl["att"]]
    ser.rates_rad_s = [tuple(a) for a in pl["rates"]]
    ser.applied_nm = [tuple(a) for a in pl["applied"]]
    ser.wheel_speed_rad_s = [tuple(a) for a in pl["wheels"]]
    ser.delta_rad = [tuple(a) for a in pl["delta"]]
    # Firmware state / command at each plant tick: the last firmware cycle at or before it.
    ft = np.asarray(fw["t_ns"], dtype=np.int64)
    idx = np.searchsorted(ft, np.asarray(ser.t_ns, dtype=np.int64), side="right") - 1
    for i in idx:
        if i < 0:
            ser.state.append(0)
            ser.body_cmd_nm.append((0.0, 0.0, 0.0))
        else:
            ser.state.append(int(fw["state"][i]))
            ser.body_cmd_nm.append(tuple(fw["body"][i]))
    fw_sent, fw_rx = sum(fw["sent"].values()), sum(fw["received"].values())
    pl_sent, pl_rx = sum(pl["sent"].values()), sum(pl["received"].values())
    wire_lost = max(0, fw_sent - pl_rx) + max(0, pl_sent - fw_rx)
    extra: dict[str, Any] = {
        "attitude_at_impact_rad": pl["attitude_at_impact_rad"],
        "frames": {"firmware_sent": fw_sent, "plant_received": pl_rx, "plant_sent": pl_sent,
                   "firmware_received": fw_rx, "wire_lost": wire_lost},
        "frames_lost_injected": fw["lost_injected"],
        "plant_late_ticks": pl["late_ticks"],
        "loop": fw["stats"],
        "imu": {"sim": imu["stats"], "firmware": fw["imu"]},
        "flood_frames": pl["flood_frames"],
        "peak_wheel_speed_rad_s": float(np.max(np.abs(np.asarray(ser.wheel_speed_rad_s))))
        if ser.wheel_speed_rad_s else 0.0,
    }
    return HilResult(scenario=sc, controller=controller, mode="realtime", adaptive=adaptive,
                     period_s=1.0 / cfg.control.rate_hz, series=ser, frame_log=fw["torque_frames"],
                     frames_sent=fw_sent + pl_sent, frames_received=fw_rx + pl_rx,
                     frames_lost=wire_lost + fw["lost_injected"], overruns=fw["overruns"], wall_s=wall_s,
                     sim_s=duration_s, fault_reason=fw["fault_reason"], extra=extra,
                     torque_limit_nm=cfg.robot.body_torque_limit_nm)


def run_realtime_cli(cfg: Config, sc: Scenario, args: argparse.Namespace) -> int:
    """``agro hil --mode realtime``: enter (or create) the namespace, fly, print."""
    ensure_private_netns(sys.argv[1:])        # returns only inside the namespace
    if args.plot or args.record:
        raise AgroError("--plot and --record are lockstep options (use --mode lockstep)")
    res = run_realtime(cfg, sc, args.controller, seed=args.seed)
    summary = res.summary()
    if args.json:
        print_json(summary)
    else:
        from hil.commands.hil import format_summary

        f = summary["frames"]
        print(format_summary(summary))
        print(f"  wire: firmware sent {f['firmware_sent']} (plant got {f['plant_received']}), plant sent "
              f"{f['plant_sent']} (firmware got {f['firmware_received']}), lost {f['wire_lost']}; "
              f"loop {summary['loop'].get('period_error_us', summary['loop'])}")
    return 0 if summary["passed"] else 1
