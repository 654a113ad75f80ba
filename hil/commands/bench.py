"""``agro bench``: the benchmark suite (numbers for the report, never CI pass/fail).

Sections (``--only`` picks some; the JSON keeps every key, null for a skipped section):

- ``control``: wall time of one ``AttitudeLaw.step`` per law and arithmetic (float, and
  fixed where ``make_law`` builds a fixed-point law for ``control.arithmetic = "fixed"``),
  fed the closed-loop states of 8 random throws in time order (so L̂ and a min-time plan
  evolve as in flight), each call timed with ``perf_counter_ns`` with the cyclic GC off
  → ``control_step_us[law][arithmetic] = {p50, p99, max, n}`` (timer overhead reported).
- ``loop``: the 1 kHz firmware loop for 60 s (``--quick``: 2 s) against the real-time HIL —
  firmware, plant + simulated ODrives, IMU simulator as three processes in a private network
  namespace (:func:`hil.bench.loop.loop_realtime`; needs root) — or, where that cannot run, against the same
  simulators in-process (:func:`hil.bench.loop.loop_inprocess`); ``loop_setup`` says which. Gives
  ``loop_period_error_us_p99``, ``loop_overruns`` and, in the same run, IMU → CAN latency
  (``imu_to_can_latency_us_p99``, :class:`hil.bench.loop.LatencyProbe`), plus two baselines: the loop with
  fake I/O (firmware + clock) and bare absolute-deadline sleeps (the machine's own stalls).
- ``io``: the step split into its parts with real sockets (:mod:`hil.bench.io`): the firmware as
  ``agro run`` builds it (flight recorder on) against the plant + simulated ODrives and the IMU
  simulator as outside processes, on the config's own buses when they are SocketCAN, else on
  udp_multicast in a private network namespace (needs root); ``--io-runs`` runs of ``--io-seconds``
  (default 10 × 3 s, ``--quick`` 2 × 2 s) plus one with python-can's generic ``recv`` →
  ``io_parts_us`` (``mavlink_poll``, ``drain.<bus>``, ``send``, ``capture``, ``telemetry``,
  ``compute``: p50/p99/max), ``io_frames_per_step``, ``io_step_us``, ``io_runs`` (every run),
  ``io_generic``, ``io_runs_without_overrun``, ``io_inprocess_step_us`` and
  ``io_step_ratio_p50`` / ``io_step_ratio_p99`` (worst run over the in-process step; goal ≤ 2).
- ``lockstep``: :func:`hil.runners.lockstep.run_lockstep` speed, simulated s per wall s →
  ``lockstep_realtime_factor`` (paper scenario, bs, median of 3 runs).
- ``montecarlo``: 10 000 throws × 1 s per law with :mod:`hil.campaigns.batch` on ``--workers``
  processes → ``monte_carlo_10k_s`` (wall time, all laws together), ``monte_carlo_success``
  (per law: fraction with |roll|, |pitch| ≤ 1° at t = 1 s) and a PNG success map.

Distributions are p50/p99/max (nearest rank). Targets are printed next to the
figures and copied into the JSON under ``targets``; missing one is never an error.
The command parses, calls and prints; the sections live in ``hil/bench/control.py``,
``hil/bench/loop.py`` (also the namespace-side half of the loop section, ``python -m
hil.bench.loop --realtime-child S``, started under ``unshare -n``), ``hil/bench/sim.py``, and
the report in ``hil/bench/report.py``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from firmware_py.commands.common import add_config_arg, config_from, print_json
from firmware_py.config import Config
from firmware_py.errors import ConfigError
from hil.bench.common import Json
from hil.bench.control import bench_control
from hil.bench.io import IO_RUN_S, IO_RUNS, bench_io
from hil.bench.loop import bench_loop
from hil.bench.report import format_report
from hil.bench.sim import bench_lockstep, bench_montecarlo, bench_montecarlo_realistic

SECTIONS = ("control", "loop", "io", "lockstep", "montecarlo")

TARGETS: dict[str, str] = {
    "control_step_us.float.p99": "< 50",
    "control_step_us.fixed.p99": "< 100",
    "loop_period_error_us_p99": "< 100",
    "loop_overruns": "== 0 in 60 s",
    "imu_to_can_latency_us_p99": "< 300",
    "io_step_ratio_p50": "<= 2",
    "io_step_ratio_p99": "<= 2",
    "io_runs_without_overrun": "10/10 at load < 2",
    "lockstep_realtime_factor": ">= 5",
    "monte_carlo_10k_s": "< 20 (2 cores)",
}


# ------------------------------------------------------------ CLI glue ---
class Progress:
    """One-line progress on stderr, only when stderr is a terminal."""

    def __init__(self) -> None:
        self.enabled = sys.stderr.isatty()

    def __call__(self, msg: str) -> None:
        if self.enabled:
            print(f"agro bench: {msg}", file=sys.stderr, flush=True)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("bench", help="benchmarks: control step, 1 kHz loop, IMU->CAN latency, lockstep "
                                     "speed, Monte Carlo",
                       description="Measure the firmware's timing figures and the Monte Carlo success rate. "
                                   "Targets are printed for reference; missing one is never an error.")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.add_argument("--only", nargs="+", choices=SECTIONS, metavar="NAME",
                   help=f"run only these sections ({', '.join(SECTIONS)})")
    p.add_argument("--quick", action="store_true",
                   help="smoke run in seconds: fewer calls, 2 s loop, 500 throws (10k time extrapolated)")
    p.add_argument("--plot-dir", metavar="DIR", default=None,
                   help="write the Monte Carlo success map PNG here "
                        "(default: bench-results, none with --quick)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes for the Monte Carlo (default: min(2, CPUs))")
    p.add_argument("--mc-substeps", type=int, default=2, metavar="N",
                   help="Monte Carlo RK4 substeps per control period (default 2; checked against 10)")
    p.add_argument("--loop-setup", choices=("auto", "realtime", "inprocess"), default="auto",
                   help="what the 1 kHz loop flies against: the multi-process real-time HIL (needs root for "
                        "a private network namespace), in-process simulators, or auto (default)")
    p.add_argument("--loop-seconds", type=float, default=None, metavar="S",
                   help="duration of the 1 kHz loop run (default 60, --quick 2)")
    p.add_argument("--io-runs", type=int, default=None, metavar="N",
                   help=f"io section: runs with the fast receive path (default {IO_RUNS}, --quick 2)")
    p.add_argument("--io-seconds", type=float, default=None, metavar="S",
                   help=f"io section: seconds per run (default {IO_RUN_S:g}, --quick 2)")
    p.add_argument("--soak", type=float, default=None, metavar="MINUTES",
                   help="only a soak: served real-time throws back to back for MINUTES (agro hil serve + "
                        "agro run in a private network namespace, needs root)")
    add_config_arg(p)
    p.set_defaults(func=run)


def run_soak_cli(cfg: Config, args: argparse.Namespace) -> int:
    """``agro bench --soak MINUTES``: the namespace, then :func:`hil.bench.soak.run_soak`."""
    from hil.bench.soak import SOAK_SCENARIO, format_soak, run_soak
    from hil.runners.netns import ensure_private_netns
    from hil.scenario import load_scenario

    if not (0.0 < args.soak <= 24 * 60):
        raise ConfigError(f"--soak: expected minutes in (0, 1440], found {args.soak:g}")
    ensure_private_netns(sys.argv[1:])
    sc = load_scenario(SOAK_SCENARIO, motor_names=tuple(m.name for m in cfg.motors))
    r = run_soak(args.config, sc, args.soak, cfg.control.rate_hz, cfg.loop.sched_priority)
    if args.json:
        print_json(r)
    else:
        print(format_soak(r))
    return 0


def run(args: argparse.Namespace) -> int:
    cfg = config_from(args)
    if args.soak is not None:
        return run_soak_cli(cfg, args)
    if args.workers < 1:
        raise ConfigError(f"--workers: expected an integer >= 1, found {args.workers}")
    if args.mc_substeps < 1:
        raise ConfigError(f"--mc-substeps: expected an integer >= 1, found {args.mc_substeps}")
    sections = tuple(args.only) if args.only else SECTIONS
    quick = bool(args.quick)
    loop_s = args.loop_seconds if args.loop_seconds is not None else (2.0 if quick else 60.0)
    if not (loop_s > 0 and math.isfinite(loop_s)):
        raise ConfigError(f"--loop-seconds: expected a number > 0, found {loop_s}")
    io_runs = args.io_runs if args.io_runs is not None else (2 if quick else IO_RUNS)
    if not 1 <= io_runs <= 1000:
        raise ConfigError(f"--io-runs: expected an integer in [1, 1000], found {io_runs}")
    io_s = args.io_seconds if args.io_seconds is not None else (2.0 if quick else IO_RUN_S)
    if not (0 < io_s <= 3600 and math.isfinite(io_s)):
        raise ConfigError(f"--io-seconds: expected a number in (0, 3600], found {io_s}")
    plot_dir = Path(args.plot_dir) if args.plot_dir else (None if quick else Path("bench-results"))
    progress = Progress()
    result: Json = {
        "quick": quick,
        "machine": {"cpus": os.cpu_count(), "loadavg_1min_start": round(os.getloadavg()[0], 2)},
        "sections": list(sections),
        "control_step_us": None,
        "loop_period_error_us_p99": None,
        "loop_overruns": None,
        "imu_to_can_latency_us_p99": None,
        "io_parts_us": None,
        "io_frames_per_step": None,
        "io_step_us": None,
        "io_runs_without_overrun": None,
        "io_step_ratio_p50": None,
        "io_step_ratio_p99": None,
        "lockstep_realtime_factor": None,
        "monte_carlo_10k_s": None,
        "monte_carlo_success": None,
    }
    if "control" in sections:
        result.update(bench_control(cfg, 3000 if quick else 50_000, progress))
    if "loop" in sections:
        result.update(bench_loop(cfg, args.config, loop_s, min(loop_s, 10.0), args.loop_setup, progress))
    if "io" in sections:
        result.update(bench_io(cfg, args.config, io_s, io_runs, progress))
    if "lockstep" in sections:
        result.update(bench_lockstep(cfg, 1 if quick else 3, progress))
    if "montecarlo" in sections:
        result.update(bench_montecarlo(cfg, 500 if quick else 10_000, args.workers, plot_dir, progress,
                                       substeps=args.mc_substeps, check_throws=100 if quick else 500))
        real_laws = tuple(dict.fromkeys(("bs", cfg.control.law) if quick
                                        else ("pd", "bs", "abs", cfg.control.law)))
        result.update(bench_montecarlo_realistic(cfg, 4 if quick else 40, real_laws, args.workers, progress))
    result["machine"]["loadavg_1min_end"] = round(os.getloadavg()[0], 2)
    result["targets"] = TARGETS
    if args.json:
        print_json(result)
    else:
        print(format_report(result))
    return 0
