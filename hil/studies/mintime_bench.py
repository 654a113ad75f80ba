"""Step time of mintime + sbs feedback, float and fixed point, over flown lockstep states.

``python -m hil.studies.mintime_bench [--throws N]`` flies the paper-realistic scenario, the
momentum-limited one and the first N campaign throws (seed 0) with mintime + sbs in lockstep, then
steps the float and the fixed-point law over every recorded state (attitude, rates, wheel speeds,
steering) in time order, each call timed with ``perf_counter_ns``, the cyclic GC off, and prints the
p50 / p99 / max per arithmetic with the machine load. A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import gc
import os
import time
from dataclasses import replace

import numpy as np

from firmware_py.config import Config, load_config
from firmware_py.control import Reference, make_law
from firmware_py.model import AxisModel
from hil.campaigns.campaign import CampaignSpec, campaign_scenario
from hil.runners.lockstep import FlightSeries, run_lockstep
from hil.scenario import load_scenario


def _series(cfg: Config, throws: int) -> list[FlightSeries]:
    names = tuple(m.name for m in cfg.motors), tuple(b.name for b in cfg.can.buses)
    out = [run_lockstep(cfg, load_scenario(s, motor_names=names[0], bus_names=names[1]), "mintime").series
           for s in ("paper-realistic", "momentum-limited")]
    spec = CampaignSpec(throws=throws, law="mintime")
    for t in spec.throw_list():
        out.append(run_lockstep(cfg, campaign_scenario(cfg, spec, t), "mintime", seed=t.seed).series)
    return out


def time_steps(cfg: Config, series: list[FlightSeries]) -> np.ndarray:
    """ns per law.step over every state of every series (a fresh law state per series)."""
    law = make_law("mintime", cfg)
    clock = time.perf_counter_ns
    out = [0.0, 0.0, 0.0]
    ref = Reference()
    samples: list[int] = []
    gc.disable()
    try:
        for ser in series:
            model = AxisModel.nominal(cfg.robot)
            st = law.new_state()
            for k in range(len(ser.t_ns)):
                d = ser.fw_delta_rad[k]
                if d != tuple(model.delta_rad):
                    model.update(cfg.robot, d[0], d[1])
                model.wheel_speed_rad_s[:] = ser.wheel_speed_rad_s[k]
                x, w = ser.attitude_rad[k], ser.rates_rad_s[k]
                t0 = clock()
                law.step(x, w, ref, model, st, out)
                samples.append(clock() - t0)
    finally:
        gc.enable()
    return np.asarray(samples, dtype=np.float64)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--throws", type=int, default=4, help="campaign throws flown besides the two scenarios")
    args = ap.parse_args(argv)
    base = load_config(None)
    cfg = replace(base, control=replace(base.control, law="mintime",
                                        mintime=replace(base.control.mintime, feedback="sbs")))
    series = _series(cfg, args.throws)
    load0 = os.getloadavg()
    for arith in ("float", "fixed"):
        c = replace(cfg, control=replace(cfg.control, arithmetic=arith))
        ns = time_steps(c, series)
        p50, p99 = np.percentile(ns, [50, 99]) / 1000.0
        print(f"{arith:5s}  {ns.size} steps  p50 {p50:.1f} us  p99 {p99:.1f} us  "
              f"max {ns.max() / 1000.0:.0f} us")
    print(f"load {load0[0]:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores, "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
