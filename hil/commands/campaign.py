"""``agro campaign``: fly N realistic throws of the unchanged firmware, resumably, locally or on Ray.

    agro campaign --throws N [--scenario paper-realistic] [--law L] [--seed S]
                  [--executor local|ray] [--address ADDR] [--workers K] --out DIR [--json] [--resume]
                  [--angle-deg A] [--rate-rad-s W] [--inertia-scale-min S] [--inertia-scale-max S]
                  [--bias-rad-s B] [--height-m H] [--vz0-m-s V] [--no-plan] [--config FILE]

Rows go to DIR/throws.csv as throws finish, the summary to DIR/summary.json, a plot to
DIR/campaign.png (:mod:`hil.campaigns.campaign`, docs/campaigns.md). Exit 0 when the campaign completed,
2 on bad input, 130 on Ctrl-C (workers stopped, rows kept, ``--resume`` continues).
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from firmware_py.commands.common import add_config_arg, config_from, print_json
from firmware_py.control import LAW_FACTORIES
from firmware_py.errors import ConfigError
from hil.campaigns.campaign import PLOT_FILE, CampaignSpec, format_summary, run_campaign
from hil.scenario import list_scenarios

EXECUTORS = ("local", "ray")
MAX_THROWS = 10_000_000
MAX_WORKERS = 4096


def _int_in(lo: int, hi: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = lo - 1
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected an integer in [{lo}, {hi}], found {text!r}")
        return v
    return parse


def _float_in(lo: float, hi: float) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected a number in [{lo:g}, {hi:g}], found {text!r}")
        return v
    return parse


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    d = CampaignSpec(throws=1)
    p = sub.add_parser("campaign", help="thousands of realistic throws in lockstep HIL, local or Ray",
                       description="Draw N throws from the realistic distribution, fly each with the "
                                   "unchanged firmware in lockstep HIL, judge it (|roll|,|pitch| <= 1 deg at "
                                   "impact, no FAULT) and against what physics allows (feasible), a CSV row "
                                   "per throw in DIR/throws.csv as it finishes; summary in DIR/summary.json.")
    p.add_argument("--throws", type=_int_in(1, MAX_THROWS), required=True, metavar="N",
                   help="number of throws")
    p.add_argument("--scenario", default=d.scenario,
                   help=f"the robot and IMU of this scenario fly the throws (default {d.scenario})")
    p.add_argument("--law", choices=sorted(LAW_FACTORIES), default=None,
                   help="control law (default: control.law of the config)")
    p.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=0, help="seed of the draw (default 0)")
    p.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="local process pool (default) or a Ray cluster (pip install -e '.[cluster]')")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster address (ray.init(address=...)); default: a local Ray cluster")
    p.add_argument("--workers", type=_int_in(1, MAX_WORKERS), default=None, metavar="K",
                   help="worker processes (default: the CPU count; ray with --address: the cluster's CPUs)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="campaign directory (rows, spec, summary, plot)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--resume", action="store_true",
                   help="continue the campaign in DIR: fly only the missing throws")
    p.add_argument("--angle-deg", type=_float_in(0.0, 90.0), default=d.angle_deg, metavar="A",
                   help=f"initial roll, pitch, yaw uniform in +-A deg (default {d.angle_deg:g})")
    p.add_argument("--rate-rad-s", type=_float_in(0.0, 50.0), default=d.rate_rad_s, metavar="W",
                   help=f"initial body rates uniform in +-W rad/s (default {d.rate_rad_s:g})")
    p.add_argument("--inertia-scale-min", type=_float_in(0.1, 10.0), default=d.inertia_scale_min, metavar="S",
                   help=f"true / configured inertia, lower end (default {d.inertia_scale_min:g})")
    p.add_argument("--inertia-scale-max", type=_float_in(0.1, 10.0), default=d.inertia_scale_max, metavar="S",
                   help=f"true / configured inertia, upper end (default {d.inertia_scale_max:g})")
    p.add_argument("--bias-rad-s", type=_float_in(0.0, 1.0), default=d.bias_rad_s, metavar="B",
                   help=f"IMU rate bias per axis uniform in +-B rad/s (default {d.bias_rad_s:g})")
    p.add_argument("--height-m", type=_float_in(0.05, 20.0), default=d.height_m, metavar="H",
                   help=f"release height (default {d.height_m:g} m)")
    p.add_argument("--vz0-m-s", type=_float_in(-10.0, 20.0), default=d.vz0_m_s, metavar="V",
                   help=f"upward speed at release (default {d.vz0_m_s:g} m/s)")
    p.add_argument("--no-plan", action="store_true",
                   help="skip the planner's certificates (feasible_plan, feasible_plan_rest) per throw: "
                        "together they cost about four times the CPU of the lockstep flight "
                        "(docs/campaigns.md)")
    add_config_arg(p)
    p.set_defaults(func=run)


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    if args.inertia_scale_min > args.inertia_scale_max:
        raise ConfigError(f"--inertia-scale-min: expected <= --inertia-scale-max = "
                          f"{args.inertia_scale_max:g}, found {args.inertia_scale_min:g}")
    if args.address is not None and args.executor != "ray":
        raise ConfigError(f"--address: only with --executor ray, found --executor {args.executor}")
    if not args.scenario.endswith(".toml") and args.scenario not in list_scenarios():
        raise ConfigError(f"--scenario: expected one of {', '.join(list_scenarios())}, "
                          f"found {args.scenario!r}")
    cfg = config_from(args)
    spec = CampaignSpec(throws=args.throws, scenario=args.scenario, law=args.law or cfg.control.law,
                        seed=args.seed, angle_deg=args.angle_deg, rate_rad_s=args.rate_rad_s,
                        inertia_scale_min=args.inertia_scale_min, inertia_scale_max=args.inertia_scale_max,
                        bias_rad_s=args.bias_rad_s, height_m=args.height_m, vz0_m_s=args.vz0_m_s,
                        plan=not args.no_plan)
    import os

    workers = args.workers or (os.cpu_count() or 1)
    out = Path(args.out)
    bar = _progress(spec.throws)
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)   # SIGTERM stops as cleanly as Ctrl-C
    try:
        summary = run_campaign(cfg, spec, out, executor=args.executor, workers=workers, address=args.address,
                               resume=args.resume, on_row=bar.update if bar else None)
    except KeyboardInterrupt:
        if bar:
            bar.close()
        print(f"agro campaign: interrupted; rows kept in {out}, continue with --resume", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, old_term)
    if bar:
        bar.close()
    _plot(out)
    if args.json:
        print_json(summary)
    else:
        print("\n".join(format_summary(summary)))
    return 0


class _Bar:
    """tqdm on stderr: throws/s (tqdm's rate) and the running success rate."""

    def __init__(self, total: int) -> None:
        from tqdm import tqdm

        self._tqdm = tqdm
        self.total = total
        self.t: Any = None

    def update(self, row: dict[str, Any], done: int, ok: int) -> None:
        if self.t is None:          # opened at the first row: set-up errors print no bar, and rows
            self.t = self._tqdm(total=self.total, initial=done - 1, unit="throw", file=sys.stderr,
                                dynamic_ncols=True, smoothing=0.05)     # kept by --resume count as done
        self.t.set_postfix_str(f"success {100 * ok / done:.1f} %", refresh=False)
        self.t.update(1)

    def close(self) -> None:
        if self.t is not None:
            self.t.close()


def _progress(total: int) -> _Bar | None:
    try:
        return _Bar(total)
    except ImportError:
        return None


def _plot(out: Path) -> None:
    try:
        from hil.plots.campaign import plot_campaign
    except ImportError:
        return
    plot_campaign(out, out / PLOT_FILE)
