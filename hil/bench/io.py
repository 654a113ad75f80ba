"""``agro bench`` section ``io``: what each part of the 1 kHz step costs with real sockets.

The firmware flies as ``agro run`` builds it — the config's buses opened with
:func:`drivers.can_bus.open_bus`, the kernel receive filters, the flight recorder (``log.dir`` in a
temporary directory), the MAVLink IMU over UDP, SCHED_FIFO, the GC policy — against outside peers:
the plant with the simulated ODrives (:func:`hil.runners.procs.plant_main`) and the IMU simulator
(:func:`hil.runners.procs.imu_main`), each a process at SCHED_FIFO below the firmware, meeting at one
CLOCK_MONOTONIC origin. The buses are the config's own when they are all SocketCAN (vcan in the
VM of ``make vcan-test``); otherwise the peers and the firmware run in a private network namespace
on udp_multicast groups (:func:`hil.runners.procs.realtime_config`; needs root).

Per run (``--io-runs``, ``--io-seconds`` each): the loop's step time, overruns, the final state and
fault, and the step split into its parts (:class:`firmware_py.stats.StepParts`: ``mavlink_poll``,
``drain.<bus>``, ``send``, ``capture``, ``telemetry``, ``compute``; p50/p99/max µs) with frames per
step (``rx.<bus>``, ``tx``) and the drains' counters. One more run uses python-can's generic
``recv`` (``fast_rx`` off) for comparison, and the in-process step (the same firmware against
simulators in one process, :func:`hil.bench.loop.loop_inprocess`) is measured in the same
invocation: ``io_step_ratio_p50`` / ``io_step_ratio_p99`` are the worst run's real-socket step over
it (goal ≤ 2). The child half runs as ``python -m hil.bench.io --child S --runs N [--config F]``.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

from firmware_py.commands.common import add_config_arg, config_from, print_json
from firmware_py.config import Config
from firmware_py.errors import AgroError
from hil.bench.common import Json, run_json_child, run_rig

IO_RUN_S = 3.0
IO_RUNS = 10
GIL_SWITCH_S = 0.0005        # as agro run


def bus_kind(cfg: Config) -> str:
    """'socketcan' when every configured bus is SocketCAN and its interface is up here (fly on them:
    vcan in the VM), else 'udp_multicast' (the same buses as groups in a private namespace)."""
    import socket
    from pathlib import Path

    if not cfg.can.buses or not all(b.uri.startswith("socketcan:") for b in cfg.can.buses):
        return "udp_multicast"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return "udp_multicast"
    present = all(Path(f"/sys/class/net/{b.uri.partition(':')[2]}").exists() for b in cfg.can.buses)
    return "socketcan" if present else "udp_multicast"


def io_config(cfg: Config, duration_s: float) -> tuple[Config, Any]:
    """A long throw (the law runs the whole time, :func:`hil.bench.loop.long_flight`) with the
    config's own overrun policy kept, so an OVERRUN fault shows."""
    from hil.bench.loop import long_flight
    from hil.runners.procs import IMU_PORT, realtime_config

    fw_cfg, sc = long_flight(cfg, duration_s)
    fw_cfg = replace(fw_cfg, loop=replace(fw_cfg.loop, overrun_fault_count=cfg.loop.overrun_fault_count))
    if bus_kind(cfg) == "socketcan":
        fw_cfg = replace(fw_cfg, imu=replace(fw_cfg.imu, url=f"udpin:127.0.0.1:{IMU_PORT}"))
    else:
        fw_cfg = realtime_config(fw_cfg, IMU_PORT)
    return fw_cfg, sc


def _firmware_main(cfg: Config, controller: str, t_start_ns: int, duration_s: float, fast_rx: bool,
                   barrier: Any, done: Any, out: Any) -> None:
    """The firmware process: ``agro run``'s assembly (buses, filters, flight recorder, RT set-up)."""
    import traceback

    log_dir = tempfile.mkdtemp(prefix="agro-bench-io-")
    try:
        from drivers.can_bus import open_bus
        from drivers.flightlog import open_recorder
        from firmware_py.assembly import build_firmware, install_receive_filters
        from firmware_py.clock import MonotonicClock
        from firmware_py.rt import apply_realtime
        from firmware_py.state_machine import FaultCode, State

        buses = {b.name: open_bus(b.uri, b.bitrate) for b in cfg.can.buses}
        clock = MonotonicClock(cfg.loop.spin_us)
        recorder = open_recorder(cfg, log_dir, law=controller, clock_now_ns=clock.now_ns)
        fw = build_firmware(cfg, clock, buses=buses, recorder=recorder, law=controller, manage_gc=True,
                            fast_rx=fast_rx, fast_tx=fast_rx)
        install_receive_filters(buses, list(fw.drivers))
        fw.on_shutdown.extend(b.shutdown for b in buses.values())
        fw.arm()
        sys.setswitchinterval(GIL_SWITCH_S)
        rt = apply_realtime(cfg.loop)
        rt_applied = rt.as_dict()
        barrier.wait(timeout=30)
        MonotonicClock(200).sleep_until(t_start_ns)
        fw.start()
        stats = fw.run(max_cycles=math.ceil(duration_s * cfg.control.rate_hz))
        done.set()
        state = fw.state
        sm = fw.sm
        fw.shutdown()
        rt.restore()
        out.put({"role": "firmware", "fast_rx": fast_rx, "rt": rt_applied, "final_state": State(state).name,
                 "fault": (f"{FaultCode(sm.fault_code).name}: {sm.fault_reason}"
                           if state is State.FAULT else ""),
                 "armed_faults": sm.armed_faults, "first_armed_fault": sm.first_armed_fault,
                 "overrun_fault": bool(fw.overrun_reason), "overrun_reason": fw.overrun_reason,
                 **stats.summary(), **fw.parts.summary(),
                 "fast_tx": [getattr(d, "fast_tx", None) is not None for d in fw.drivers],
                 "drains": {d.name: {"kind": d.reader.kind, "drains": d.stats.drains,
                                     "frames": d.stats.frames, "filtered": d.stats.filtered,
                                     "errors": d.stats.errors}
                            for d in fw.rx_drains},
                 "receive_errors": fw.receive_errors,
                 "closing_line": fw.parts.one_line()})
    except BaseException:
        done.set()
        out.put({"role": "firmware", "error": traceback.format_exc()})
    finally:
        shutil.rmtree(log_dir, ignore_errors=True)


def one_run(cfg: Config, duration_s: float, fast_rx: bool, controller: str = "bs") -> Json:
    """Firmware + plant + IMU processes for ``duration_s`` (inside the namespace for udp_multicast)."""
    fw_cfg, sc = io_config(cfg, duration_s)
    load = os.getloadavg()[0]
    results = run_rig(fw_cfg, sc, duration_s, _firmware_main,
                      lambda t0, barrier, done, out: (fw_cfg, controller, t0, duration_s, fast_rx, barrier,
                                                      done, out),
                      "agro-bench-io", "io benchmark")
    fw = dict(results["firmware"])
    fw["loadavg_1min"] = round(load, 2)
    fw["plant_late_ticks"] = results["plant"].get("late_ticks")
    fw.pop("role", None)
    return fw


def io_child(cfg: Config, duration_s: float, runs: int, generic_runs: int = 1) -> Json:
    """The runs (in the namespace when the buses are udp_multicast): ``runs`` with the fast drain,
    ``generic_runs`` with python-can's generic recv."""
    kind = bus_kind(cfg)
    if kind == "udp_multicast":
        from hil.runners.netns import in_private_netns, setup_loopback

        if not in_private_netns():
            raise AgroError("the udp_multicast io benchmark must run inside the private network namespace")
        setup_loopback()
    fast = [one_run(cfg, duration_s, True) for _ in range(runs)]
    generic = [one_run(cfg, duration_s, False) for _ in range(generic_runs)]
    return {"bus_kind": kind, "fast": fast, "generic": generic}


def _run_child(cfg_path: str | None, kind: str, duration_s: float, runs: int) -> tuple[Json | None, str]:

    from hil.runners.netns import ENV_MARK, can_create

    cmd = [sys.executable, "-m", "hil.bench.io", "--child", str(duration_s), "--runs", str(runs)]
    if cfg_path:
        cmd += ["--config", cfg_path]
    env = dict(os.environ)
    if kind == "udp_multicast":
        ok, why = can_create()
        if not ok:
            return None, why
        env[ENV_MARK] = "1"
        cmd = ["unshare", "-n", "--", *cmd]
    return run_json_child(cmd, env, (runs + 1) * (duration_s + 70.0), "io benchmark child")


def _worst(runs: Sequence[Json], key: str) -> float:
    vals = [r["step_us"][key] for r in runs if isinstance(r.get("step_us"), dict)]
    return max(vals) if vals else math.nan


def bench_io(cfg: Config, cfg_path: str | None, duration_s: float, runs: int,
             progress: Callable[[str], None]) -> Json:
    """The section's keys (module docstring). Real sockets unavailable: every key None and
    ``io_unavailable`` says why."""
    from hil.bench.loop import loop_inprocess

    kind = bus_kind(cfg)
    progress(f"io: {runs} x {duration_s:g} s fast drain + 1 x generic recv, firmware + peers over {kind}")
    child, why = _run_child(cfg_path, kind, duration_s, runs)
    progress(f"io: in-process step for {duration_s:g} s (same firmware, simulators in one process)")
    inproc = loop_inprocess(cfg, duration_s)
    base = inproc["loop_step_us"]
    out: Json = {"io_bus_kind": kind, "io_run_s": duration_s, "io_inprocess_step_us": base,
                 "io_unavailable": why or None}
    if child is None:
        out.update({"io_runs": None, "io_generic": None, "io_parts_us": None, "io_frames_per_step": None,
                    "io_step_us": None, "io_runs_without_overrun": None, "io_step_ratio_p50": None,
                    "io_step_ratio_p99": None})
        return out
    fast, generic = child["fast"], child["generic"]
    errors = [r["error"] for r in (*fast, *generic) if "error" in r]
    if errors:
        raise AgroError(f"io benchmark: a firmware run failed: {errors[0].strip().splitlines()[-1]}")
    first = fast[0]
    clean = sum(1 for r in fast if not r["overrun_fault"])
    out.update({
        "io_runs": fast,
        "io_generic": generic[0] if generic else None,
        "io_parts_us": first["parts_us"],
        "io_frames_per_step": first["frames_per_step"],
        "io_step_us": first["step_us"],
        "io_runs_without_overrun": f"{clean}/{len(fast)}",
        "io_step_ratio_p50": round(_worst(fast, "p50") / base["p50"], 2) if base["p50"] else None,
        "io_step_ratio_p99": round(_worst(fast, "p99") / base["p99"], 2) if base["p99"] else None,
    })
    return out


def format_io(r: Json) -> list[str]:
    """Report lines of the section."""
    lines = [f"io ({r.get('io_bus_kind')}, {r.get('io_run_s')} s per run):"]
    if r.get("io_runs") is None:
        lines.append(f"  real sockets unavailable: {r.get('io_unavailable')}")
        return lines
    base = r["io_inprocess_step_us"]
    lines.append(f"  in-process step p50/p99/max {base['p50']}/{base['p99']}/{base['max']} us")
    generic = [r["io_generic"]] if r["io_generic"] else []
    for label, runs in (("fast", r["io_runs"]), ("generic python-can", generic)):
        for i, run in enumerate(runs):
            st = run["step_us"]
            lines.append(f"  {label} run {i + 1} (load {run['loadavg_1min']}): step p50/p99/max "
                         f"{st['p50']}/{st['p99']}/{st['max']} us, overruns {run['overruns']}, "
                         f"{run['final_state']}" + (f" ({run['fault']})" if run["fault"] else ""))
            if i == 0:
                lines.append(f"    {run['closing_line']}")
    lines.append(f"  runs without OVERRUN {r['io_runs_without_overrun']}; worst step / in-process: "
                 f"p50 x{r['io_step_ratio_p50']}, p99 x{r['io_step_ratio_p99']} (goal <= 2)")
    return lines


def _child_main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="hil.bench.io")
    ap.add_argument("--child", type=float, required=True, metavar="S")
    ap.add_argument("--runs", type=int, default=IO_RUNS)
    add_config_arg(ap)
    a = ap.parse_args(argv)
    print_json(io_child(config_from(a), a.child, a.runs))
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
