"""Step time of the sbs law, float and fixed point, with and without the momentum budget.

    python -m hil.studies.step_time [--config FILE] [--scenario S ...] [--reps N] [--json]

Flies each scenario in lockstep HIL under the configured sbs law and records what the firmware's
law saw every period (attitude, rates, steering, measured wheel speeds), then times one
``AttitudeLaw.step`` per recorded state with ``perf_counter_ns`` (GC off), the states in time order
``reps`` times over, the steering and wheel speeds written into the model outside the timed call
as the loop does. ``agro bench --only control`` times the laws on a nominal model without wheel
speeds, where the budget never runs; this is the figure for the budgeted law. A benchmark (a
report figure, never a test): print it with the machine load, which moves p99 the most.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import time
from array import array
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from firmware_py.config import Config, load_config
from firmware_py.control import Reference, make_law
from firmware_py.model import AxisModel
from hil.bench.common import percentiles_us
from hil.bench.control import timer_overhead_ns
from hil.runners.lockstep import run_lockstep
from hil.scenario import load_scenario

SCENARIOS = ("momentum-limited", "paper-realistic", "chatter-corner", "tumbling", "paper", "inertia-minus20")
# one recorded law input: attitude, rates, steering (δ1, δ2), measured wheel speeds
State = tuple[Sequence[float], Sequence[float], Sequence[float], Sequence[float]]


def flown_states(cfg: Config, scenarios: Sequence[str]) -> list[State]:
    """The law inputs of every period of the lockstep flights, flight after flight."""
    states: list[State] = []
    for name in scenarios:
        sc = load_scenario(name, motor_names=tuple(m.name for m in cfg.motors),
                           bus_names=tuple(b.name for b in cfg.can.buses))
        ser = run_lockstep(cfg, sc, "sbs").series
        states.extend(zip(ser.attitude_rad, ser.rates_rad_s, ser.fw_delta_rad, ser.wheel_speed_rad_s,
                          strict=True))
    return states


def time_steps(cfg: Config, states: Sequence[State], reps: int) -> array[int]:
    """ns per ``step`` of the sbs law built from ``cfg`` over ``states`` (``reps`` passes, one state)."""
    law = make_law("sbs", cfg)
    st = law.new_state()
    model = AxisModel.nominal(cfg.robot)
    ref, out = Reference(), [0.0, 0.0, 0.0]
    step, clock, robot = law.step, time.perf_counter_ns, cfg.robot
    samples = array("q", bytes(8 * len(states) * reps))
    k = 0
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(reps):
            for x, w, d, wheels in states:
                if d[0] != model.delta_rad[0] or d[1] != model.delta_rad[1]:
                    model.update(robot, d[0], d[1])
                mw = model.wheel_speed_rad_s
                mw[0], mw[1], mw[2], mw[3] = wheels
                t0 = clock()
                step(x, w, ref, model, st, out)
                samples[k] = clock() - t0
                k += 1
    finally:
        if was_enabled:
            gc.enable()
    return samples


def variants(cfg: Config) -> dict[str, Config]:
    """float / fixed arithmetic × momentum budget on / off, the rest of ``cfg`` as given."""
    c = cfg.control
    on, off = replace(c.momentum, enabled=True), replace(c.momentum, enabled=False)
    return {f"{arith} {label}": replace(cfg, control=replace(c, law="sbs", arithmetic=arith, momentum=mom))
            for arith in ("fixed", "float") for label, mom in (("budget", on), ("no budget", off))}


def study(cfg: Config, scenarios: Sequence[str], reps: int) -> dict[str, Any]:
    states = flown_states(cfg, scenarios)
    load_before = os.getloadavg()
    res: dict[str, Any] = {name: percentiles_us(time_steps(c, states, reps))
                           for name, c in variants(cfg).items()}
    return {"step_us": res, "states": len(states), "reps": reps, "scenarios": list(scenarios),
            "timer_overhead_us": round(timer_overhead_ns() / 1000.0, 3),
            "loadavg": [round(v, 2) for v in load_before],
            "loadavg_after": [round(v, 2) for v in os.getloadavg()],
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.studies.step_time",
                                 description="Step time of the sbs law over flown lockstep states.")
    ap.add_argument("--config", default=None, help="firmware config (TOML; default: the shipped one)")
    ap.add_argument("--scenario", action="append", default=None,
                    help=f"scenario to fly, repeatable (default: {', '.join(SCENARIOS)})")
    ap.add_argument("--reps", type=int, default=5, help="passes over the recorded states (default 5)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    a = ap.parse_args(argv)
    if a.reps < 1:
        ap.error(f"--reps: expected an integer >= 1, found {a.reps}")
    r = study(load_config(a.config), a.scenario or SCENARIOS, a.reps)
    if a.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"{r['date']}: {r['states']} flown states x {r['reps']}, load {r['loadavg']} -> "
          f"{r['loadavg_after']}, timer {r['timer_overhead_us']} us")
    for name, p in r["step_us"].items():
        print(f"  sbs {name:12s} p50 {p['p50']:7.2f}  p99 {p['p99']:7.2f}  max {p['max']:9.2f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
