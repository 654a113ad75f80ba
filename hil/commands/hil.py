"""``agro hil``: fly a scenario against the unchanged firmware, in lockstep or in real time.

    agro hil --scenario paper --controller bs --mode lockstep [--json] [--plot F.png] [--record DIR]
    agro hil --list

``--mode realtime`` runs firmware, motor drivers + plant, and IMU as separate processes on
python-can ``udp_multicast`` inside a private network namespace (DESIGN §7); as root,
``agro hil`` creates the namespace itself (re-exec under ``unshare -n``), otherwise it refuses.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from firmware_py.commands.common import (
    add_arithmetic_arg,
    add_config_arg,
    config_from,
    print_json,
    with_arithmetic,
)
from firmware_py.config import Config
from firmware_py.control import LAW_FACTORIES
from firmware_py.errors import ConfigError
from hil.scenario import list_scenarios, load_scenario

MODES = ("lockstep", "realtime")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("hil", help="hardware-in-the-loop: the firmware flies the simulated robot",
                       description="Fly one scenario (hil/scenarios/*.toml) with the unchanged firmware "
                                   "against the simulated robot: ODrive CANSimple motor drivers on CAN, a "
                                   "MAVLink IMU, the rigid-body plant with the scenario's real-robot effects "
                                   "and faults. Checks the scenario's expected outcome (exit 1 if not met).")
    p.add_argument("--scenario", default="paper", help="scenario name or path to a .toml (default: paper)")
    p.add_argument("--controller", choices=sorted(LAW_FACTORIES), default="bs",
                   help="control law (default bs)")
    p.add_argument("--mode", choices=MODES, default="lockstep",
                   help="lockstep (one process, simulated clock) or realtime (processes, namespace)")
    p.add_argument("--seed", type=int, default=0, help="noise / fault seed (default 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds to run (default: the scenario's: impact + 50 ms)")
    p.add_argument("--json", action="store_true", help="print one JSON object (DESIGN §8 keys + HIL keys)")
    p.add_argument("--plot", metavar="FILE.png", help="draw attitude, torque, wheel speeds, state (lockstep)")
    p.add_argument("--record", metavar="DIR", help="record the flight (CAN, MAVLink, telemetry) under DIR")
    p.add_argument("--list", action="store_true", help="list the scenarios and their expected outcomes")
    add_arithmetic_arg(p)
    add_config_arg(p)
    p.set_defaults(func=run)


def _is_tty() -> bool:
    return sys.stdout.isatty() and sys.stderr.isatty()


def _recorder_factory(directory: str, made: list[Any] | None = None) -> Callable[..., Any]:
    from drivers.flightlog import FlightRecorder

    def make(now_ns: Callable[[], int], cfg: Config, law: str) -> Any:
        rec = FlightRecorder(directory, cfg.log, config=cfg, law=law, clock_now_ns=now_ns)
        if made is not None:
            made.append(rec)
        return rec

    return make


def check_record_dir(directory: str) -> None:
    """``--record DIR`` was asked for: refuse up front (ConfigError naming DIR and the reason)
    when DIR cannot be created or written, instead of flying without a log."""
    p = Path(directory)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".agro-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"--record {directory}: cannot create the flight log directory: "
                          f"{exc.strerror or exc}") from exc


def list_text(cfg: Config) -> str:
    lines = [f"{'scenario':<18} expected outcome", f"{'-' * 18} {'-' * 60}"]
    for name in list_scenarios():
        sc = load_scenario(name, motor_names=tuple(m.name for m in cfg.motors),
                           bus_names=tuple(b.name for b in cfg.can.buses))
        lines.append(f"{name:<18} {sc.expect.describe()}")
        lines.append(f"{'':<18}   {sc.description}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    cfg = with_arithmetic(config_from(args), args)
    if args.list:
        print(list_text(cfg))
        return 0
    sc = load_scenario(args.scenario, motor_names=tuple(m.name for m in cfg.motors),
                       bus_names=tuple(b.name for b in cfg.can.buses))
    if args.duration is not None:
        if not (0.0 < args.duration <= 60.0):
            raise ConfigError(f"--duration: expected a number in (0, 60] s, found {args.duration}")
        sc = replace(sc, duration_s=args.duration)
    if args.record:
        check_record_dir(args.record)
    if args.mode == "realtime":
        from hil.realtime import run_realtime_cli

        return run_realtime_cli(cfg, sc, args)
    from hil.lockstep import run_lockstep

    bar: Any = None
    progress = None
    if _is_tty() and not args.json:
        from tqdm import tqdm

        bar = tqdm(total=round(sc.run_s * 1000), unit="ms", desc=f"hil {sc.name}", leave=False)

        def progress(t_s: float) -> None:
            bar.n = min(round(t_s * 1000), bar.total)
            bar.refresh()

    recorders: list[Any] = []
    factory = _recorder_factory(args.record, recorders) if args.record else None
    try:
        res = run_lockstep(cfg, sc, args.controller, seed=args.seed, recorder_factory=factory,
                           progress=progress)
    finally:
        if bar is not None:
            bar.close()
    summary = res.summary()
    if args.plot:
        from hil.hil_plots import plot_hil

        plot_hil(res, args.plot)
    if args.json:
        print_json(summary)
    else:
        print(format_summary(summary))
    failed = [r.stopped for r in recorders if r.stopped]
    if failed:
        raise ConfigError(f"--record {args.record}: the flight was not recorded completely: {failed[0]}")
    return 0 if summary["passed"] else 1


def format_summary(s: dict[str, Any]) -> str:
    """Readable summary of one HIL run."""
    settle = s["settle_ms"]
    ok = "PASS" if s["passed"] else "FAIL"
    lines = [f"agro hil  scenario {s['scenario']}  controller {s['controller']}  mode {s['mode']}",
             f"  expected  {s['expected_text']}",
             f"  outcome   {s['outcome']}  [{ok}]" + (f"  ({s['why']})" if s["why"] else "")]
    if s.get("fault_reason"):
        lines.append(f"  fault     {s['fault_reason']}")
    if s.get("fault_detect_ms") is not None:
        lines.append(f"  detected  {s['fault_detect_ms']:.1f} ms after injection; torque applied to the "
                     f"robot zero {s.get('applied_torque_zero_after_fault_ms')} ms after FAULT")
    if s.get("control_start_ms") is not None:
        lines.append(f"  control   AIRBORNE {s['control_start_ms']:.0f} ms after release, flight "
                     f"{s['flight_ms']:.0f} ms")
        lines.append("  settle (from control start): " + "  ".join(
            f"{k} deg {'never' if v is None else f'{v:.0f} ms'}" for k, v in settle.items()))
    if s.get("impact_attitude_deg") is not None:
        r, p, y = s["impact_attitude_deg"]
        lines.append(f"  at impact roll {r:.3f}  pitch {p:.3f}  yaw {y:.3f} deg")
    peak = s["peak_torque_nm"]
    lines.append("  peak body torque  " + "  ".join(f"{a} {v:.2f}" for a, v in zip("xyz", peak, strict=True))
                 + f" N·m   peak wheel speed {s.get('peak_wheel_speed_rad_s', 0.0):.0f} rad/s")
    lines.append(f"  CAN frames sent {s['frames_sent']}  lost {s['frames_lost']}   overruns "
                 f"{s['overruns']}   realtime factor {s['realtime_factor']:.2f}x")
    return "\n".join(lines)


__all__ = ["MODES", "format_summary", "register", "run"]
