"""``agro sim``: one offline throw with the paper's model (docs/design.md §13)."""

from __future__ import annotations

import argparse

import numpy as np

from firmware_py.commands.common import (
    add_arithmetic_arg,
    add_config_arg,
    config_from,
    finite_float,
    json_safe,
    plot_file,
    positive_float,
    print_json,
    seed_arg,
    with_arithmetic,
)
from firmware_py.control import LAW_FACTORIES, make_law
from firmware_py.errors import ConfigError
from hil.metrics import smoothness_lines
from hil.runners.offline import PAPER_X0_DEG, SimResult, simulate


def _int_arg(text: str) -> int:
    """argparse type: an integer; '1e8' is refused with the value named (no float truncation)."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, found {text!r}") from None


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("sim", help="simulate one throw offline (paper model)",
                       description="Fly one throw of the paper's rigid-body model under a control law: "
                                   "1 kHz control with zero-order hold, per-axis torque clamp, RK4 plant.")
    p.add_argument("--controller", choices=sorted(LAW_FACTORIES), default=None,
                   help="control law (default: control.law of the config)")
    p.add_argument("--disturbance", choices=("none", "paper"), default="none",
                   help="external disturbance L: none, or the paper's offset + 2 rad/s sine + noise")
    p.add_argument("--duration", type=positive_float, default=1.0, metavar="S",
                   help="simulated seconds (default 1.0)")
    p.add_argument("--x0", type=finite_float, nargs=3, metavar=("R", "P", "Y"), default=list(PAPER_X0_DEG),
                   help="initial roll, pitch, yaw in degrees (default: the paper's -22.5 22.5 0)")
    p.add_argument("--rates", type=finite_float, nargs=3, metavar=("P", "Q", "R"), default=[0.0, 0.0, 0.0],
                   help="initial body rates about x, y, z in rad/s (default 0 0 0)")
    p.add_argument("--seed", type=seed_arg, default=0, help="disturbance noise seed (default 0)")
    p.add_argument("--substeps", type=_int_arg, default=10,
                   help="RK4 steps per control period (default 10, i.e. 10 kHz at 1 kHz control)")
    add_arithmetic_arg(p)
    p.add_argument("--json", action="store_true", help="print one JSON object (keys: see docs/hil.md)")
    p.add_argument("--plot", metavar="FILE.png", type=plot_file,
                   help="draw attitude, rates, torque (and L vs L̂) to a PNG; "
                   "a planning law (mintime) also writes planned vs flown to FILE.plan.png")
    add_config_arg(p)
    p.set_defaults(func=run)


MAX_DURATION_S = 60.0          # as agro hil
MIN_PERIODS = 2                # the summary needs at least two control periods
MAX_SUBSTEPS = 1000
MAX_PLANT_STEPS = 5_000_000    # duration x rate x substeps: about a minute of RK4 at most
MAX_ABS_X0_DEG = 360.0
MAX_ABS_RATE_RAD_S = 1e4


def check_bounds(args: argparse.Namespace, rate_hz: float) -> None:
    """One ConfigError naming the flag, the value and the accepted range."""
    lo_s = MIN_PERIODS / rate_hz
    if not lo_s <= args.duration <= MAX_DURATION_S:
        raise ConfigError(f"--duration: expected a number in [{lo_s:g}, {MAX_DURATION_S:g}] s "
                          f"({MIN_PERIODS} control periods at {rate_hz:g} Hz .. {MAX_DURATION_S:g} s), "
                          f"found {args.duration:g}")
    if not 1 <= args.substeps <= MAX_SUBSTEPS:
        raise ConfigError(f"--substeps: expected an integer in [1, {MAX_SUBSTEPS}], found {args.substeps}")
    steps = args.duration * rate_hz * args.substeps
    if steps > MAX_PLANT_STEPS:
        raise ConfigError(f"--duration {args.duration:g} x {rate_hz:g} Hz x --substeps {args.substeps}: "
                          f"{steps:.3g} plant steps, expected at most {MAX_PLANT_STEPS:.3g}")
    for flag, values, lim, unit in (("--x0", args.x0, MAX_ABS_X0_DEG, "deg"),
                                    ("--rates", args.rates, MAX_ABS_RATE_RAD_S, "rad/s")):
        for v in values:
            if abs(v) > lim:
                raise ConfigError(f"{flag}: expected numbers in [-{lim:g}, {lim:g}] {unit}, found {v:g}")


def diverged(res: SimResult) -> bool:
    """True when the integration blew up: a non-finite attitude, rate or torque anywhere."""
    return not (np.isfinite(res.x_rad).all() and np.isfinite(res.rates_rad_s).all()
                and np.isfinite(res.u_nm).all())


def run(args: argparse.Namespace) -> int:
    cfg = with_arithmetic(config_from(args), args)
    check_bounds(args, cfg.control.rate_hz)
    controller = args.controller or cfg.control.law
    law = make_law(controller, cfg)
    res = simulate(cfg, controller, law=law, x0_deg=args.x0, rates0_rad_s=args.rates,
                   duration_s=args.duration, disturbance=args.disturbance, seed=args.seed,
                   substeps=args.substeps)
    summary = res.summary(law.adaptive)
    summary["diverged"] = diverged(res)
    if summary["diverged"]:
        # NaN compares false with every band: the settle times computed from it mean nothing
        settle = summary.get("settle_ms")
        if isinstance(settle, dict):
            summary["settle_ms"] = dict.fromkeys(settle)
    summary = json_safe(summary)
    if args.plot:
        from hil.plots.paper import plot_sim

        plot_sim(res, args.plot, adaptive=law.adaptive)
        if res.plan_x_rad is not None:  # a planning law (mintime): planned vs flown, next to FILE
            from hil.plots.mintime import plan_plot_path, plot_plan

            plot_plan(res, plan_plot_path(args.plot))
    if args.json:
        print_json(summary)
    else:
        print(format_summary(summary, res))
    return 0


def _num(v: object, fmt: str) -> str:
    return format(v, fmt) if isinstance(v, int | float) else "n/a"


def format_summary(s: dict[str, object], res: SimResult) -> str:
    settle = s["settle_ms"]
    assert isinstance(settle, dict)
    lines = [
        f"controller {s['controller']}  disturbance {s['disturbance']}  duration {s['duration_s']} s  "
        f"x0 {s['x0_deg']} deg  rates0 {s['rates0_rad_s']} rad/s",
        "",
        "  settle band   time after which max |attitude error| stays inside",
    ]
    for k, v in settle.items():
        lines.append(f"  {k:>6} deg    " + ("never" if v is None else f"{v:.0f} ms"))
    peak = s["peak_torque_nm"]
    assert isinstance(peak, list)
    final = s["final_error_deg"]
    lines += ["", "  final error  " + (f"{final:.4f} deg" if isinstance(final, float) else "not finite"),
              "  peak torque  " + "  ".join(f"{a} {_num(v, '.2f')}" for a, v in zip("xyz", peak, strict=True))
              + " N·m"]
    lines += smoothness_lines(s)
    if "disturbance_estimate_error" in s:
        est = _num(s["disturbance_estimate_error"], ".4f")
        lines.append(f"  mean |L - L_hat| after 0.7 s  {est} rad/s^2 "
                     f"(mean |L| {_num(s['disturbance_mean_abs'], '.4f')})")
    if s.get("diverged"):
        lines += ["", "  DIVERGED: the simulation produced non-finite attitude / rates / torque; "
                      "no settle time, no final error"]
    return "\n".join(lines)
