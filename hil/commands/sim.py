"""``agro sim``: one offline throw with the paper's model (DESIGN §8)."""

from __future__ import annotations

import argparse

from firmware_py.commands.common import (
    add_arithmetic_arg,
    add_config_arg,
    config_from,
    finite_float,
    positive_float,
    print_json,
    with_arithmetic,
)
from firmware_py.control import LAW_FACTORIES, make_law
from firmware_py.errors import ConfigError
from hil.sim import PAPER_X0_DEG, SimResult, simulate


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("sim", help="simulate one throw offline (paper model)",
                       description="Fly one throw of the paper's rigid-body model under a control law: "
                                   "1 kHz control with zero-order hold, per-axis torque clamp, RK4 plant.")
    p.add_argument("--controller", choices=sorted(LAW_FACTORIES), default="bs",
                   help="control law (default: bs)")
    p.add_argument("--disturbance", choices=("none", "paper"), default="none",
                   help="external disturbance L: none, or the paper's offset + 2 rad/s sine + noise")
    p.add_argument("--duration", type=positive_float, default=1.0, metavar="S",
                   help="simulated seconds (default 1.0)")
    p.add_argument("--x0", type=finite_float, nargs=3, metavar=("R", "P", "Y"), default=list(PAPER_X0_DEG),
                   help="initial roll, pitch, yaw in degrees (default: the paper's -22.5 22.5 0)")
    p.add_argument("--rates", type=finite_float, nargs=3, metavar=("P", "Q", "R"), default=[0.0, 0.0, 0.0],
                   help="initial body rates about x, y, z in rad/s (default 0 0 0)")
    p.add_argument("--seed", type=int, default=0, help="disturbance noise seed (default 0)")
    p.add_argument("--substeps", type=int, default=10,
                   help="RK4 steps per control period (default 10, i.e. 10 kHz at 1 kHz control)")
    add_arithmetic_arg(p)
    p.add_argument("--json", action="store_true", help="print one JSON object (DESIGN §8 keys)")
    p.add_argument("--plot", metavar="FILE.png", help="draw attitude, rates, torque (and L vs L̂) to a PNG; "
                   "a planning law (mintime) also writes planned vs flown to FILE.plan.png")
    add_config_arg(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.substeps < 1:
        raise ConfigError(f"--substeps: expected an integer >= 1, found {args.substeps}")
    cfg = with_arithmetic(config_from(args), args)
    law = make_law(args.controller, cfg)
    res = simulate(cfg, args.controller, law=law, x0_deg=args.x0, rates0_rad_s=args.rates,
                   duration_s=args.duration, disturbance=args.disturbance, seed=args.seed,
                   substeps=args.substeps)
    summary = res.summary(law.adaptive)
    if args.plot:
        from hil.plots import plot_sim

        plot_sim(res, args.plot, adaptive=law.adaptive)
        if res.plan_x_rad is not None:  # a planning law (mintime): planned vs flown, next to FILE
            from hil.mintime_plot import plan_plot_path, plot_plan

            plot_plan(res, plan_plot_path(args.plot))
    if args.json:
        print_json(summary)
    else:
        print(format_summary(summary, res))
    return 0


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
    lines += ["", f"  final error  {s['final_error_deg']:.4f} deg",
              "  peak torque  " + "  ".join(f"{a} {v:.2f}" for a, v in zip("xyz", peak, strict=True))
              + " N·m"]
    if "disturbance_estimate_error" in s:
        lines.append(f"  mean |L - L_hat| after 0.7 s  {s['disturbance_estimate_error']:.4f} rad/s^2 "
                     f"(mean |L| {s['disturbance_mean_abs']:.4f})")
    return "\n".join(lines)
