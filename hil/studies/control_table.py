"""Smoothness table of one law over the realistic scenarios (lockstep HIL, deterministic).

    python -m hil.studies.control_table [--controller LAW] [--config FILE] [--scenario S ...] [--json]

One row per scenario: outcome, 1° settle (ms from control start), torque TV per axis (N·m per ms)
and reversals per axis — the figures of docs/control.md. Also flies the ideal ``paper`` throw in
``agro sim`` for the 1° settle there.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from typing import Any

from firmware_py.config import Config, load_config
from firmware_py.control import make_law
from hil.runners.lockstep import run_lockstep
from hil.runners.offline import simulate
from hil.scenario import load_scenario

SCENARIOS = ("paper", "paper-realistic", "tumbling", "inertia-plus20", "inertia-minus20", "steering-free",
             "imu-latency")
TV_GOAL_NM_PER_MS = 1.0
REVERSALS_GOAL = 4


def row(cfg: Config, scenario: str, controller: str) -> dict[str, Any]:
    sc = load_scenario(scenario, motor_names=tuple(m.name for m in cfg.motors),
                       bus_names=tuple(b.name for b in cfg.can.buses))
    s = run_lockstep(cfg, sc, controller).summary()
    smooth = (max(s["torque_tv_nm_per_ms"]) <= TV_GOAL_NM_PER_MS
              and max(s["torque_reversals"]) <= REVERSALS_GOAL)
    return {"scenario": scenario, "passed": s["passed"], "why": s["why"], "settle_1_ms": s["settle_ms"]["1"],
            "impact_tilt_deg": s.get("impact_tilt_deg"), "tv": s["torque_tv_nm_per_ms"],
            "reversals": s["torque_reversals"], "smooth": smooth}


def table(cfg: Config, controller: str, scenarios: Sequence[str]) -> dict[str, Any]:
    rows = [row(cfg, name, controller) for name in scenarios]
    sim = simulate(cfg, controller, law=make_law(controller, cfg)).summary(False)
    return {"controller": controller, "rows": rows, "sim_paper_settle_1_ms": sim["settle_ms"]["1"],  # type: ignore[index]
            "sim_paper_tv": sim["torque_tv_nm_per_ms"], "sim_paper_reversals": sim["torque_reversals"]}


def format_table(t: dict[str, Any]) -> str:
    lines = [f"controller {t['controller']}   agro sim paper: 1° settle {t['sim_paper_settle_1_ms']} ms, TV "
             + " / ".join(f"{v:.2f}" for v in t["sim_paper_tv"]),
             f"{'scenario':<17} {'pass':<5} {'1° ms':>6}  {'TV x / y / z (N·m/ms)':<24} "
             f"{'reversals':<12} goal"]
    for r in t["rows"]:
        tv = " / ".join(f"{v:.2f}" for v in r["tv"])
        rev = " / ".join(str(v) for v in r["reversals"])
        s1 = "-" if r["settle_1_ms"] is None else f"{r['settle_1_ms']:.0f}"
        lines.append(f"{r['scenario']:<17} {'yes' if r['passed'] else 'NO':<5} {s1:>6}  {tv:<24} {rev:<12} "
                     f"{'ok' if r['smooth'] and r['passed'] else 'MISS'}"
                     + (f"  ({r['why']})" if r["why"] else ""))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.studies.control_table", description=__doc__)
    ap.add_argument("--controller", default=None, help="law (default: control.law of the config)")
    ap.add_argument("--config", default=None, help="config file (default: config/agro.toml)")
    ap.add_argument("--scenario", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    t = table(cfg, args.controller or cfg.control.law, args.scenario)
    print(json.dumps(t) if args.json else format_table(t))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
