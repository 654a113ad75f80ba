"""``agro hil``: fly a scenario against the unchanged firmware, in lockstep or in real time.

    agro hil --scenario paper --controller bs --mode lockstep [--json] [--plot F.png] [--record DIR]
    agro hil --list
    agro hil serve --config FILE [--scenario NAME] [--seed N] [--wait S] [--mavlink URL]
                   [--only-nodes NAMES | --skip-nodes NAMES] [--repeat N] [--watchdog-ms MS] [--json]
                   [--record DIR] [--plot FILE.png] [--sched-priority N]

``agro hil serve`` is the simulated robot as a real-time service on the config's own CAN buses
and MAVLink link (:mod:`hil.runners.serve`, docs/hil-serve.md); the real ``agro run`` flies against it.
``--mode realtime`` is a thin runner over both: inside a private network namespace (udp_multicast on ``lo``)
it starts ``agro hil serve`` and ``agro run`` as separate processes and reports serve's result
(:mod:`hil.runners.realtime`); as root ``agro hil`` creates the namespace itself (re-exec under
``unshare -n``), otherwise it refuses. Argument handling and report formatting are here; the
runner and the service return results.
"""

from __future__ import annotations

import argparse
import math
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
    plot_file,
    print_json,
    seed_arg,
    with_arithmetic,
)
from firmware_py.config import Config, mavlink_url_problem
from firmware_py.control import LAW_FACTORIES
from firmware_py.errors import ConfigError
from hil.metrics import smoothness_lines
from hil.scenario import list_scenarios, load_scenario

MODES = ("lockstep", "realtime")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("hil", help="hardware-in-the-loop: the firmware flies the simulated robot",
                       description="Fly one scenario (hil/scenarios/*.toml) with the unchanged firmware "
                                   "against the simulated robot: ODrive CANSimple motor drivers on CAN, a "
                                   "MAVLink IMU, the rigid-body plant with the scenario's real-robot effects "
                                   "and faults. Checks the scenario's expected outcome (exit 1 if not met).")
    p.add_argument("--scenario", default="paper", help="scenario name or path to a .toml (default: paper)")
    p.add_argument("--controller", choices=sorted(LAW_FACTORIES), default=None,
                   help="control law (default: control.law of the config)")
    p.add_argument("--mode", choices=MODES, default="lockstep",
                   help="lockstep (one process, simulated clock) or realtime (processes, namespace)")
    p.add_argument("--seed", type=seed_arg, default=0, help="noise / fault seed (default 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds to run (default: the scenario's: impact + 50 ms)")
    p.add_argument("--json", action="store_true", help="print one JSON object (metric keys + HIL keys)")
    p.add_argument("--plot", metavar="FILE.png", type=plot_file,
                   help="draw attitude, torque, wheel speeds, state")
    p.add_argument("--record", metavar="DIR", help="record the flight (CAN, MAVLink, telemetry) under DIR "
                                                   "(realtime: serve's CAN logs in DIR/serve, agro run's "
                                                   "flight log in DIR/firmware)")
    p.add_argument("--list", action="store_true", help="list the scenarios and their expected outcomes")
    add_arithmetic_arg(p)
    add_config_arg(p)
    p.set_defaults(func=run)
    hsub = p.add_subparsers(dest="hil_command", metavar="serve", parser_class=type(p))
    register_serve(hsub)


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _mavlink_url(text: str) -> str:
    """argparse type: a URL pymavlink opens as meant, port in [0, 65535] (as imu.url)."""
    problem = mavlink_url_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(f"expected {problem}, found {text!r}")
    return text


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, found {text!r}")
    return v


def _float_in(lo: float, hi: float, what: str, *, lo_open: bool = False, note: str = ""
              ) -> Callable[[str], float]:
    """argparse type: a float in [lo, hi] (``lo_open``: (lo, hi]); else "expected WHAT in ..."."""
    interval = f"{'(' if lo_open else '['}{lo:.12g}, {hi:.12g}]{note}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan                       # fails both comparisons below
        if not ((lo < v) if lo_open else (lo <= v)) or not v <= hi:
            raise argparse.ArgumentTypeError(f"expected {what} in {interval}, found {text!r}")
        return v

    return parse


_wait_s = _float_in(0.0, 3600.0, "seconds", lo_open=True)
_watchdog_ms = _float_in(0.0, 3_600_000.0, "milliseconds", note=" (0 = off)")


def _sched_priority(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v <= 98:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 98] (0 = no SCHED_FIFO), "
                                         f"found {text!r}")
    return v


def register_serve(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("serve", help="the simulated robot as a real-time service for the real agro run",
                       description="Serve the simulated robot on the config's own [[can.bus]] URIs (the "
                                   "configured motor drivers: ODrive CANSimple, CubeMars AK in MIT mode) "
                                   "and the other end of its imu.url (a MAVLink autopilot), "
                                   "wait for the firmware (agro run), then fly the scenario's throw(s) in "
                                   "real time and judge each. Exit 0 if every throw met the scenario's "
                                   "expected outcome, 1 if not, 2 on set-up errors.")
    add_config_arg(p)
    p.add_argument("--scenario", default="paper", help="scenario name or path to a .toml (default: paper)")
    p.add_argument("--seed", type=seed_arg, default=0, help="noise / fault seed (default 0)")
    p.add_argument("--wait", type=_wait_s, default=30.0, metavar="S",
                   help="seconds to wait for the firmware to appear (default 30)")
    p.add_argument("--mavlink", default=None, metavar="URL", type=_mavlink_url,
                   help="the autopilot's end of the MAVLink link (default: derived from imu.url)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--only-nodes", type=_names, default=(), metavar="NAMES",
                   help="serve only these motors (comma-separated names); the rest are real hardware")
    g.add_argument("--skip-nodes", type=_names, default=(), metavar="NAMES",
                   help="leave these motors (comma-separated names) to real hardware on the bus")
    p.add_argument("--repeat", type=_positive_int, default=1, metavar="N",
                   help="fly N throws back to back, each judged (default 1)")
    p.add_argument("--watchdog-ms", type=_watchdog_ms, default=100.0, metavar="MS",
                   help="the simulated ODrives' watchdog (axis.config.watchdog_timeout): in closed loop, "
                        "no Set_Input_Torque for MS → WATCHDOG_TIMER_EXPIRED; 0 = off (default 100)")
    p.add_argument("--sched-priority", type=_sched_priority, default=None, metavar="N",
                   help="SCHED_FIFO priority of the simulated robot's loop, 0 = none (default: the config's "
                        "loop.sim_sched_priority, 70); below the firmware's loop.sched_priority")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (agro hil --json keys + throws)")
    p.add_argument("--record", metavar="DIR", help="write every CAN frame either side sent (candump -l "
                                                   "format, can-<bus>.log) and summary.json under DIR")
    p.add_argument("--plot", metavar="FILE.png", type=plot_file,
                   help="draw the (first failed, else last) throw")
    p.set_defaults(func=run_serve)


def _override_notes(cfg: Config, sc: Any) -> list[str]:
    """The scenario's [firmware] settings the served config does not have (the firmware runs
    from its own file, so serve can only point them out)."""
    want = sc.firmware_config(cfg)
    notes = []
    if want.robot.wheel_speed_limit_rad_s != cfg.robot.wheel_speed_limit_rad_s:
        notes.append(f"robot.wheel_speed_limit_rad_s = {want.robot.wheel_speed_limit_rad_s:g}")
    if want.control.steering != cfg.control.steering:
        notes.append(f"control.steering.mode = {want.control.steering.mode!r}, "
                     f"choose = {want.control.steering.choose!r}")
    if want.control.body_box != cfg.control.body_box:
        notes.append(f"control.body_box = {str(want.control.body_box).lower()}")
    return notes


def run_serve(args: argparse.Namespace) -> int:
    """``agro hil serve``: options → :class:`hil.runners.serve.Server` → summary, exit 0/1 (2 via
    AgroError)."""
    from hil.runners.serve import ServeInterruptedError, ServeOptions, Server, combined_summary

    cfg = config_from(args)
    sc = load_scenario(args.scenario, motor_names=tuple(m.name for m in cfg.motors),
                       bus_names=tuple(b.name for b in cfg.can.buses))
    if args.record:
        check_record_dir(args.record)          # before flying: a verdict must not be lost to a bad DIR
    opts = ServeOptions(seed=args.seed, wait_s=args.wait, mavlink_url=args.mavlink,
                        only_nodes=args.only_nodes, skip_nodes=args.skip_nodes, repeat=args.repeat,
                        record=bool(args.record), watchdog_ms=args.watchdog_ms,
                        sched_priority=args.sched_priority)

    def on_flown(n: int) -> None:       # inside serve's loop: one line, nothing computed
        print(f"agro hil serve: throw {n} of {args.repeat} flown", file=sys.stderr, flush=True)

    def on_throw(res: Any) -> None:      # after the loop: the per-throw summaries
        if not args.json:
            print(format_summary(res.summary()), flush=True)

    def on_rt(rep: Any) -> None:         # once, before the loop: say what real time is missing
        if rep.problems:
            print(f"agro hil serve: {rep.incomplete_text()}", file=sys.stderr, flush=True)

    server = Server(cfg, sc, opts, on_throw=on_throw, on_flown=on_flown, on_rt=on_rt)
    notes = _override_notes(cfg, sc)
    if notes:
        print(f"agro hil serve: note: scenario {sc.name} assumes the firmware runs with "
              + "; ".join(notes), file=sys.stderr)
    buses = ", ".join(f"{b.name} {b.uri}" for b in cfg.can.buses)
    print(f"agro hil serve: scenario {sc.name}, {len(server.served)} motors on {buses}; MAVLink "
          f"{server.mavlink_url}; waiting up to {args.wait:g} s for the firmware (Ctrl-C stops)",
          file=sys.stderr, flush=True)
    interrupted = False
    try:
        throws = server.run()
    except ServeInterruptedError as exc:
        throws, interrupted = exc.throws, True
        print(f"agro hil serve: {exc}", file=sys.stderr)
    finally:
        server.close()
    summary = combined_summary(throws)
    # the firmware flies its own config: a scenario setting it lacks changes the flight (a served
    # paper throw with the config's 150 rad/s wheel-speed guard settles 5 deg ~25 ms later than the
    # scenario's own lockstep flight, docs/hil-serve.md), so the JSON says so too
    summary["firmware_overrides_not_applied"] = notes
    if args.record:
        from pathlib import Path

        server.write_record(args.record)
        Path(args.record, "summary.json").write_text(json_text(summary), encoding="utf-8")
    if args.plot and throws:
        from hil.plots.flight import plot_hil

        plot_hil(next((t for t in throws if not t.summary()["passed"]), throws[-1]), args.plot)
    if args.json:
        print_json(summary)
    elif len(throws) > 1:
        ok = sum(1 for t in summary["throws"] if t["passed"])
        print(f"agro hil serve: {ok} of {len(throws)} throws met the expected outcome")
    if interrupted:
        return 130
    return 0 if summary["passed"] else 1


def json_text(obj: Any) -> str:
    import json

    return json.dumps(obj, indent=1, default=str) + "\n"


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
    if args.controller is None:
        args.controller = cfg.control.law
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
        return run_realtime_mode(sc, args)
    from hil.runners.lockstep import run_lockstep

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
        from hil.plots.flight import plot_hil

        plot_hil(res, args.plot)
    if args.json:
        print_json(summary)
    else:
        print(format_summary(summary))
    failed = [r.stopped for r in recorders if r.stopped]
    if failed:
        raise ConfigError(f"--record {args.record}: the flight was not recorded completely: {failed[0]}")
    return 0 if summary["passed"] else 1


def run_realtime_mode(sc: Any, args: argparse.Namespace) -> int:
    """``agro hil --mode realtime``: the namespace, then serve + agro run."""
    from hil.runners.netns import ensure_private_netns
    from hil.runners.realtime import run_served
    from hil.runners.serve import ServeArgumentError

    if args.duration is not None:
        raise ServeArgumentError("--duration: a lockstep option (a served flight lasts the scenario's run)")
    ensure_private_netns(sys.argv[1:])        # returns only inside the namespace
    res = run_served(args.config, sc, controller=args.controller, seed=args.seed,
                     arithmetic=getattr(args, "arithmetic", None), record_dir=args.record, plot=args.plot)
    summary = res.summary
    rt_missing = (summary.get("serve_rt") or {}).get("problems")
    if rt_missing:                            # serve said it on its stderr, which the runner keeps
        print(f"agro hil: the simulated robot ran without: {'; '.join(rt_missing)}", file=sys.stderr)
    if args.json:
        print_json(summary)
    else:
        print(format_summary(summary))
        fw = summary["firmware"]
        print(f"  firmware  agro run exit {fw['exit_code']}, overruns {fw['overruns']}; "
              f"{fw['last_line']}")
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
    lines += smoothness_lines(s)
    lines.append(f"  CAN frames sent {s['frames_sent']}  lost {s['frames_lost']}   overruns "
                 f"{s['overruns']}   realtime factor {s['realtime_factor']:.2f}x"
                 + (f" (wall), {s['realtime_factor_cpu']:.2f}x per core (sim_s / cpu_s)"
                    if s.get("realtime_factor_cpu") else ""))
    return "\n".join(lines)


__all__ = ["MODES", "format_summary", "register", "run", "run_serve"]
